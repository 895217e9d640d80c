"""YEI 3-Space Sensor (firmware 2.x, "TSS") wired protocol, sans-I/O.

One command table serves both sides: the host encodes commands and decodes replies and streams; the
virtual device parses commands and encodes replies. Sources: YEI/Yost Labs *3-Space Sensor User's
Manual* §3.2, §4.1–4.5 and the official Python API 2.0.2.3 (`command_dict`, `threespace_api.py`);
docs/protocols.md records how gspd reads them. Every multi-byte value is big-endian (Manual §4.2.1).

Start bytes: ``0xF7`` binary command, ``0xF9`` binary command with response header, ``:`` ASCII
command, ``;`` ASCII command with response header (Manual §4.2).
"""

from __future__ import annotations

import functools
import math
import struct
from dataclasses import dataclass
from enum import IntFlag
from typing import Iterable, Sequence

from .errors import LocalProtocolError, RemoteProtocolError

START_BINARY = 0xF7
START_BINARY_HEADER = 0xF9
START_ASCII = ord(":")
START_ASCII_HEADER = ord(";")
EMPTY_SLOT = 0xFF
WIRED_LOGICAL_ID = 0xFE  # logical-ID header field on wired links (Manual §4.4.1)
STREAM_ECHO = 0xFF  # command-echo header field of streamed packets (Manual §4.4.1)
MAX_STREAM_BYTES = 256  # wired limit on one packet's slot data (Manual §3.2.1)
TIMESTAMP_MODULUS = 1 << 32  # µs timestamps are uint32 and wrap after ~71.6 min


# --------------------------------------------------------------------------------------------
# The command table (protocols.md §1.6), as data. Formats are struct codes without the '>' prefix;
# 'Ns' is an N-byte ASCII string. `bound` is the largest plausible |value| of one output element,
# used to reject misaligned stream packets (NaN/Inf are always rejected).
# --------------------------------------------------------------------------------------------

_PI = math.pi * 1.0001
_GYRO = math.radians(2000.0) * 1.25  # ±2000 dps is the widest gyro range (cmd 125), with margin
_ACCEL = 8.0 * 1.25  # ±8 g widest accelerometer range (cmd 121)
_RAW = 1.0e6  # raw counts: float "counts", 16-bit sensors


@dataclass(frozen=True, slots=True)
class Command:
    """One row of the command table."""

    number: int
    name: str
    in_fmt: str = ""
    out_fmt: str = ""
    bound: float = math.inf

    @property
    def in_len(self) -> int:
        return struct.calcsize(">" + self.in_fmt)

    @property
    def out_len(self) -> int:
        return struct.calcsize(">" + self.out_fmt)

    @property
    def in_fields(self) -> tuple[str, ...]:
        return expand_format(self.in_fmt)

    @property
    def out_fields(self) -> tuple[str, ...]:
        return expand_format(self.out_fmt)


# fmt: off
COMMANDS: tuple[Command, ...] = (
    # Orientation (Manual §4.5.1). Quaternions x,y,z,w; Euler pitch,yaw,roll in radians.
    Command(0x00, "get_tared_orientation_as_quaternion", out_fmt="4f", bound=1.0001),
    Command(0x01, "get_tared_orientation_as_euler_angles", out_fmt="3f", bound=_PI),
    Command(0x02, "get_tared_orientation_as_rotation_matrix", out_fmt="9f", bound=1.0001),
    Command(0x03, "get_tared_orientation_as_axis_angle", out_fmt="4f", bound=2 * _PI),
    Command(0x04, "get_tared_orientation_as_two_vectors", out_fmt="6f", bound=1.0001),
    Command(0x05, "get_difference_quaternion", out_fmt="4f", bound=1.0001),
    Command(0x06, "get_untared_orientation_as_quaternion", out_fmt="4f", bound=1.0001),
    Command(0x07, "get_untared_orientation_as_euler_angles", out_fmt="3f", bound=_PI),
    Command(0x08, "get_untared_orientation_as_rotation_matrix", out_fmt="9f", bound=1.0001),
    Command(0x09, "get_untared_orientation_as_axis_angle", out_fmt="4f", bound=2 * _PI),
    Command(0x0A, "get_untared_orientation_as_two_vectors", out_fmt="6f", bound=1.0001),
    Command(0x0B, "get_tared_two_vectors_in_sensor_frame", out_fmt="6f", bound=1.0001),
    Command(0x0C, "get_untared_two_vectors_in_sensor_frame", out_fmt="6f", bound=1.0001),
    # Configuration writes (Manual §4.5.7).
    Command(0x10, "set_euler_angle_decomposition_order", in_fmt="B"),
    Command(0x13, "offset_with_current_orientation"),
    Command(0x14, "reset_base_offset"),
    Command(0x15, "offset_with_quaternion", in_fmt="4f"),
    Command(0x16, "set_base_offset_with_current_orientation"),
    # Normalized / corrected / other data (Manual §4.5.2–4.5.4).
    Command(0x20, "get_all_normalized_component_sensor_data", out_fmt="9f", bound=_GYRO),
    Command(0x21, "get_normalized_gyro_rate", out_fmt="3f", bound=_GYRO),
    Command(0x22, "get_normalized_accelerometer_vector", out_fmt="3f", bound=1.0001),
    Command(0x23, "get_normalized_compass_vector", out_fmt="3f", bound=1.0001),
    Command(0x25, "get_all_corrected_component_sensor_data", out_fmt="9f", bound=_GYRO + _ACCEL),
    Command(0x26, "get_corrected_gyro_rate", out_fmt="3f", bound=_GYRO),
    Command(0x27, "get_corrected_accelerometer_vector", out_fmt="3f", bound=_ACCEL),
    Command(0x28, "get_corrected_compass_vector", out_fmt="3f", bound=10.0),
    Command(0x29, "get_corrected_linear_acceleration_in_global_space", out_fmt="3f", bound=_ACCEL),
    Command(0x2B, "get_temperature_c", out_fmt="f", bound=200.0),
    Command(0x2C, "get_temperature_f", out_fmt="f", bound=400.0),
    Command(0x2D, "get_confidence_factor", out_fmt="f", bound=1.0001),
    Command(0x30, "correct_raw_gyro_data", in_fmt="3f", out_fmt="3f"),
    Command(0x31, "correct_raw_accelerometer_data", in_fmt="3f", out_fmt="3f"),
    Command(0x32, "correct_raw_compass_data", in_fmt="3f", out_fmt="3f"),
    # Raw data (Manual §4.5.5): float counts.
    Command(0x40, "get_all_raw_component_sensor_data", out_fmt="9f", bound=_RAW),
    Command(0x41, "get_raw_gyroscope_rate", out_fmt="3f", bound=_RAW),
    Command(0x42, "get_raw_accelerometer_data", out_fmt="3f", bound=_RAW),
    Command(0x43, "get_raw_compass_data", out_fmt="3f", bound=_RAW),
    # Streaming (Manual §4.5.6, §3.2.1). 0x54's output is the slot set's packet (see stream_format).
    Command(0x50, "set_streaming_slots", in_fmt="8B"),
    Command(0x51, "get_streaming_slots", out_fmt="8B"),
    Command(0x52, "set_streaming_timing", in_fmt="3I"),
    Command(0x53, "get_streaming_timing", out_fmt="3I"),
    Command(0x54, "get_streaming_batch"),
    Command(0x55, "start_streaming"),
    Command(0x56, "stop_streaming"),
    Command(0x5F, "update_current_timestamp", in_fmt="I"),
    # Tare (Manual §4.5.7).
    Command(0x60, "tare_with_current_orientation"),
    Command(0x61, "tare_with_quaternion", in_fmt="4f"),
    Command(0x62, "tare_with_rotation_matrix", in_fmt="9f"),
    Command(0x69, "set_reference_vector_mode", in_fmt="B"),
    # 0x6A: the Manual's table says 6 bytes, the Python API and the Manual's own example send 1 byte.
    Command(0x6A, "set_oversample_rate", in_fmt="B"),
    Command(0x6B, "set_gyroscope_enabled", in_fmt="B"),
    Command(0x6C, "set_accelerometer_enabled", in_fmt="B"),
    Command(0x6D, "set_compass_enabled", in_fmt="B"),
    Command(0x74, "set_axis_directions", in_fmt="B"),
    Command(0x78, "reset_filter"),
    Command(0x79, "set_accelerometer_range", in_fmt="B"),
    Command(0x7B, "set_filter_mode", in_fmt="B"),
    Command(0x7D, "set_gyroscope_range", in_fmt="B"),
    Command(0x7E, "set_compass_range", in_fmt="B"),
    # Configuration reads (Manual §4.5.8).
    Command(0x80, "get_tare_orientation_as_quaternion", out_fmt="4f"),
    Command(0x81, "get_tare_orientation_as_rotation_matrix", out_fmt="9f"),
    Command(0x84, "get_current_update_rate", out_fmt="I"),
    # 0x8E: not in the Manual's tables we cite; YEI's own Python API (threespace_api.py,
    # getCompassEnabledState) reads it as one byte.
    Command(0x8E, "get_compass_enabled_state", out_fmt="B"),
    Command(0x8F, "get_axis_directions", out_fmt="B"),
    Command(0x98, "get_filter_mode", out_fmt="B"),
    # 0x9A: like 0x8E, read as one byte by YEI's Python API (threespace_api.py, getGyroscopeRange).
    Command(0x9A, "get_gyroscope_range", out_fmt="B"),
    Command(0x9C, "get_euler_angle_decomposition_order", out_fmt="B"),
    Command(0x9F, "get_offset_orientation_as_quaternion", out_fmt="4f"),
    Command(0xA5, "begin_gyroscope_autocalibration"),
    # General / system (Manual §4.5.13, §4.5.15).
    Command(0xC4, "set_led_mode", in_fmt="B"),
    Command(0xC8, "get_led_mode", out_fmt="B"),
    Command(0xDD, "set_wired_response_header_bitfield", in_fmt="I"),
    Command(0xDE, "get_wired_response_header_bitfield", out_fmt="I"),
    Command(0xDF, "get_firmware_version_string", out_fmt="12s"),
    Command(0xE0, "restore_factory_settings"),
    Command(0xE1, "commit_settings"),
    Command(0xE2, "software_reset"),
    Command(0xE3, "set_sleep_mode", in_fmt="B"),
    Command(0xE4, "get_sleep_mode", out_fmt="B"),
    Command(0xE5, "enter_bootloader"),
    Command(0xE6, "get_hardware_version_string", out_fmt="32s"),
    Command(0xE7, "set_uart_baud_rate", in_fmt="I"),
    Command(0xE8, "get_uart_baud_rate", out_fmt="I"),
    Command(0xE9, "set_usb_mode", in_fmt="B"),
    Command(0xEA, "get_usb_mode", out_fmt="B"),
    Command(0xED, "get_serial_number", out_fmt="I"),
    Command(0xEE, "set_led_color", in_fmt="3f"),
    Command(0xEF, "get_led_color", out_fmt="3f"),
    Command(0xFA, "get_button_state", out_fmt="B"),
)
# fmt: on

BY_NUMBER: dict[int, Command] = {c.number: c for c in COMMANDS}
BY_NAME: dict[str, Command] = {c.name: c for c in COMMANDS}

# Commands allowed in a streaming slot (Manual §3.2.1, cmd 80; battery commands omitted: wired USB).
STREAMABLE: frozenset[int] = frozenset(
    [*range(0x00, 0x0D), *range(0x20, 0x24), *range(0x25, 0x2A), 0x2B, 0x2C, 0x2D, *range(0x40, 0x44), 0xFA]
)

# Euler decomposition orders of command 16 (Manual §4.5.7).
EULER_ORDERS: dict[int, str] = {0: "XYZ", 1: "YZX", 2: "ZXY", 3: "ZYX", 4: "XZY", 5: "YXZ"}
FILTER_MODES: dict[int, str] = {0: "IMU (no orientation)", 1: "Kalman", 2: "Q-COMP", 3: "Q-GRAD"}  # command 123, §4.5.6
GYRO_RANGES_DPS: dict[int, float] = {0: 250.0, 1: 500.0, 2: 2000.0}  # command 125's codes, ±°/s (§4.5.7; 2 the default)


def command(ref: int | str | Command) -> Command:
    """Look a command up by number, name or row; an unknown one is a local error."""
    if isinstance(ref, Command):
        return ref
    try:
        return BY_NUMBER[ref] if isinstance(ref, int) else BY_NAME[ref]
    except KeyError:
        raise LocalProtocolError(f"unknown YEI 3-Space command {ref!r}") from None


def expand_format(fmt: str) -> tuple[str, ...]:
    """'3f' -> ('f','f','f'); '12s' -> ('12s',): one entry per value."""
    out: list[str] = []
    count = ""
    for ch in fmt:
        if ch.isdigit():
            count += ch
            continue
        if ch == "s":
            out.append(f"{count or 1}s")
        else:
            out.extend(ch * int(count or 1))
        count = ""
    return tuple(out)


# --------------------------------------------------------------------------------------------
# Response header (Manual §4.4.1; commands 221/222). Fields appear in ascending bit order.
# --------------------------------------------------------------------------------------------


class HeaderFlags(IntFlag):
    SUCCESS = 0x01
    TIMESTAMP = 0x02
    ECHO = 0x04
    CHECKSUM = 0x08
    LOGICAL_ID = 0x10
    SERIAL = 0x20
    LENGTH = 0x40


HEADER_ALL = HeaderFlags(0x7F)
# What gspd programs: success, timestamp, echo, checksum and length (the official API's 0x47 + checksum).
HEADER_GSPD = HeaderFlags.SUCCESS | HeaderFlags.TIMESTAMP | HeaderFlags.ECHO | HeaderFlags.CHECKSUM | HeaderFlags.LENGTH

_HEADER_FIELDS: tuple[tuple[HeaderFlags, str, str], ...] = (
    (HeaderFlags.SUCCESS, "success", "B"),
    (HeaderFlags.TIMESTAMP, "timestamp_us", "I"),
    (HeaderFlags.ECHO, "echo", "B"),
    (HeaderFlags.CHECKSUM, "checksum", "B"),
    (HeaderFlags.LOGICAL_ID, "logical_id", "B"),
    (HeaderFlags.SERIAL, "serial", "I"),
    (HeaderFlags.LENGTH, "length", "B"),
)


@dataclass(frozen=True, slots=True)
class ResponseHeader:
    """Decoded header; a field is None when its bit is not set."""

    success: int | None = None
    timestamp_us: int | None = None
    echo: int | None = None
    checksum: int | None = None
    logical_id: int | None = None
    serial: int | None = None
    length: int | None = None


@functools.cache
def header_fields(flags: int) -> tuple[tuple[str, str], ...]:
    """(name, struct code) of the fields present for `flags`, in wire order."""
    flags = int(flags)
    if flags & ~0x7F:
        raise LocalProtocolError(f"response-header bitfield 0x{flags:X} sets bits above bit 6")
    return tuple((name, code) for bit, name, code in _HEADER_FIELDS if flags & bit)


def header_format(flags: int) -> str:
    return "".join(code for _, code in header_fields(flags))


def header_size(flags: int) -> int:
    return struct.calcsize(">" + header_format(flags))


def encode_header(flags: int, header: ResponseHeader) -> bytes:
    """Binary header for `flags`; every selected field must be set."""
    values = []
    for name, _ in header_fields(flags):
        value = getattr(header, name)
        if value is None:
            raise LocalProtocolError(f"response header 0x{flags:02X} needs field {name!r}")
        values.append(value)
    return struct.pack(">" + header_format(flags), *values)


def decode_header(flags: int, data: bytes | bytearray | memoryview) -> ResponseHeader:
    names = [name for name, _ in header_fields(flags)]
    size = header_size(flags)
    if len(data) < size:
        raise RemoteProtocolError(f"response header 0x{flags:02X} needs {size} bytes, got {len(data)}")
    values = struct.unpack_from(">" + header_format(flags), data)
    return ResponseHeader(**dict(zip(names, values)))


def encode_header_ascii(flags: int, header: ResponseHeader) -> str:
    """ASCII header: the selected fields in decimal, comma-separated, in wire order (Manual §4.4.1)."""
    encode_header(flags, header)  # validates presence and ranges
    return ",".join(str(getattr(header, name)) for name, _ in header_fields(flags))


def checksum(data: bytes | bytearray | memoryview) -> int:
    """Additive checksum: sum of the bytes mod 256 (command packets: cmd + data; headers: data)."""
    return sum(data) & 0xFF


def make_header(
    flags: int,
    payload: bytes,
    *,
    success: int = 0,
    timestamp_us: int = 0,
    echo: int = STREAM_ECHO,
    serial: int = 0,
) -> ResponseHeader:
    """Header for a reply carrying `payload`, with checksum and length derived from it."""
    f = int(flags)  # plain int: IntFlag arithmetic is slow on the streaming path
    return ResponseHeader(
        success=success if f & 0x01 else None,
        timestamp_us=timestamp_us % TIMESTAMP_MODULUS if f & 0x02 else None,
        echo=echo if f & 0x04 else None,
        checksum=checksum(payload) if f & 0x08 else None,
        logical_id=WIRED_LOGICAL_ID if f & 0x10 else None,
        serial=serial if f & 0x20 else None,
        length=len(payload) if f & 0x40 else None,
    )


# --------------------------------------------------------------------------------------------
# Payload codecs.
# --------------------------------------------------------------------------------------------

Value = float | int | bytes


def pack_values(fmt: str, values: Sequence[Value]) -> bytes:
    fields = expand_format(fmt)
    if len(values) != len(fields):
        raise LocalProtocolError(f"format {fmt!r} takes {len(fields)} values, got {len(values)}")
    try:
        return struct.pack(">" + fmt, *values)
    except struct.error as exc:
        raise LocalProtocolError(f"cannot pack {values!r} as {fmt!r}: {exc}") from None


def unpack_values(fmt: str, data: bytes | bytearray | memoryview) -> tuple[Value, ...]:
    return struct.unpack(">" + fmt, data)


def format_ascii_values(fmt: str, values: Sequence[Value]) -> str:
    """Device-side ASCII: floats as %.5f, integers in decimal, strings raw, comma-separated."""
    out = []
    for code, value in zip(expand_format(fmt), values, strict=True):
        if code == "f":
            out.append(f"{float(value):.5f}")
        elif code.endswith("s"):
            out.append(bytes(value).decode("ascii", "replace"))
        else:
            out.append(str(int(value)))
    return ",".join(out)


def parse_ascii_values(fmt: str, text: str) -> tuple[Value, ...]:
    """Host-side ASCII reply parse; accepts spaces and '-0.00000'. Wrong field count is remote error."""
    fields = expand_format(fmt)
    parts = [p.strip() for p in text.split(",")] if text else []
    if len(fields) == 1 and fields[0].endswith("s"):
        return (text.encode("ascii", "replace"),)
    if len(parts) != len(fields):
        raise RemoteProtocolError(f"expected {len(fields)} comma-separated values, got {len(parts)}: {text!r}")
    try:
        return tuple(float(p) if code == "f" else int(float(p)) for code, p in zip(fields, parts))
    except ValueError:
        raise RemoteProtocolError(f"non-numeric field in ASCII reply {text!r}") from None


def _ascii_number(value: Value) -> str:
    """Fixed point: the sensor's ASCII alphabet has no 'e', 'inf' or 'nan' (Manual §4.2.2)."""
    if isinstance(value, float):
        if not math.isfinite(value):
            raise LocalProtocolError(f"ASCII commands cannot carry {value!r}")
        decimals = 1 if value == 0 else max(1, 8 - math.floor(math.log10(abs(value))))  # 9 significant digits
        text = f"{value:.{decimals}f}".rstrip("0")
        return text + "0" if text.endswith(".") else text
    return str(int(value))


# --------------------------------------------------------------------------------------------
# Host side: command encoders and one-shot reply decoding.
# --------------------------------------------------------------------------------------------


def encode_command(ref: int | str | Command, *args: Value, header: bool = False) -> bytes:
    """Binary command packet: start, cmd, data, checksum over cmd+data (Manual §4.2.1, Fig.)."""
    cmd = command(ref)
    data = pack_values(cmd.in_fmt, args)
    start = START_BINARY_HEADER if header else START_BINARY
    return bytes([start, cmd.number]) + data + bytes([checksum(bytes([cmd.number]) + data)])


def encode_ascii_command(ref: int | str | Command, *args: Value, header: bool = False) -> bytes:
    """ASCII command line ':<n>[,v]*\\n' (Manual §4.2.2)."""
    cmd = command(ref)
    pack_values(cmd.in_fmt, args)  # validates count and ranges
    start = ";" if header else ":"
    text = start + str(cmd.number) + "".join("," + _ascii_number(a) for a in args) + "\n"
    return text.encode("ascii")


def stream_format(slots: Sequence[int]) -> str:
    """Concatenated output format of the non-empty slots, in slot order (Manual §3.2.1)."""
    return "".join(BY_NUMBER[s].out_fmt for s in slots if s != EMPTY_SLOT)


def validate_slots(slots: Sequence[int]) -> tuple[int, ...]:
    """Eight slot bytes; raises RemoteProtocolError where the device would reset them all to 0xFF."""
    slots = tuple(int(s) for s in slots)
    if len(slots) != 8:
        raise LocalProtocolError(f"streaming needs 8 slots, got {len(slots)}")
    for s in slots:
        if s != EMPTY_SLOT and s not in STREAMABLE:
            raise RemoteProtocolError(f"command 0x{s:02X} cannot be streamed")
    if struct.calcsize(">" + stream_format(slots)) > MAX_STREAM_BYTES:
        raise RemoteProtocolError(f"slot outputs exceed {MAX_STREAM_BYTES} bytes")
    return slots


def pad_slots(slots: Iterable[int]) -> tuple[int, ...]:
    """Pad a short slot list with empty slots to the eight the device wants."""
    slots = list(slots)
    return tuple(slots + [EMPTY_SLOT] * (8 - len(slots)))


@dataclass(frozen=True, slots=True)
class Reply:
    command: int
    values: tuple[Value, ...]
    header: ResponseHeader | None = None


class _NeedData:
    __slots__ = ()

    def __repr__(self) -> str:
        return "NEED_DATA"


NEED_DATA = _NeedData()


class ReplyDecoder:
    """Decodes the reply to one command: binary (fixed length) or ASCII (one CRLF line).

    `header_flags` is the device's header bitfield for 0xF9/';' commands, or 0 for 0xF7/':'.
    Binary replies to commands with no output and no header never arrive; do not wait for them.
    `out_fmt` overrides the table (command 0x54, whose output is the slot set's packet).
    """

    def __init__(self, ref: int | str | Command, header_flags: int = 0, *, ascii: bool = False, out_fmt: str | None = None):
        self.command = command(ref)
        self.flags = int(header_flags)
        self.ascii = ascii
        self.out_fmt = self.command.out_fmt if out_fmt is None else out_fmt
        self._buf = bytearray()
        self._size = header_size(self.flags) + struct.calcsize(">" + self.out_fmt)
        if self._size == 0 and not ascii:
            raise LocalProtocolError(f"command {self.command.name} sends no binary reply without a header")

    @property
    def size(self) -> int:
        """Bytes of a binary reply (header and payload)."""
        return self._size

    def receive_data(self, data: bytes) -> None:
        self._buf += data

    def next_event(self) -> Reply | _NeedData:
        if self.ascii:
            end = self._buf.find(b"\r\n")
            if end < 0:
                return NEED_DATA
            line = self._buf[:end].decode("ascii", "replace")
            del self._buf[: end + 2]
            return self._parse_ascii(line)
        if len(self._buf) < self._size:
            return NEED_DATA
        packet = bytes(self._buf[: self._size])
        del self._buf[: self._size]
        hsize = header_size(self.flags)
        header = decode_header(self.flags, packet) if self.flags else None
        payload = packet[hsize:]
        if header is not None:
            self._check_header(header, payload, len(payload), checksum(payload))
        return Reply(self.command.number, unpack_values(self.out_fmt, payload), header)

    def _check_header(self, header: ResponseHeader, payload: bytes, length: int, ck: int) -> None:
        if header.success not in (None, 0):
            raise RemoteProtocolError(f"device reports failure {header.success} for {self.command.name}")
        if header.echo is not None and header.echo != self.command.number:
            raise RemoteProtocolError(f"echo 0x{header.echo:02X} does not match command 0x{self.command.number:02X}")
        if header.length is not None and header.length != length:
            raise RemoteProtocolError(f"header length {header.length} != {length}")
        if header.checksum is not None and header.checksum != ck:
            raise RemoteProtocolError(f"header checksum 0x{header.checksum:02X} != 0x{ck:02X}")

    def _parse_ascii(self, line: str) -> Reply:
        names = [name for name, _ in header_fields(self.flags)]
        parts = line.split(",")
        if len(parts) < len(names):
            raise RemoteProtocolError(f"ASCII reply {line!r} lacks its {len(names)} header fields")
        header = None
        if names:
            try:
                header = ResponseHeader(**{n: int(p) for n, p in zip(names, parts)})
            except ValueError:
                raise RemoteProtocolError(f"non-numeric ASCII header in {line!r}") from None
            if header.success not in (None, 0):
                raise RemoteProtocolError(f"device reports failure {header.success} for {self.command.name}")
        data = ",".join(parts[len(names):])
        if header is not None:
            wire = (data + "\r\n").encode("ascii", "replace") if data else b""
            self._check_header(header, wire, len(wire), checksum(wire))
        values = parse_ascii_values(self.out_fmt, data) if self.out_fmt else ()
        return Reply(self.command.number, values, header)


# --------------------------------------------------------------------------------------------
# Host side: the streaming decoder.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Frame:
    """One streamed packet: the values of each non-empty slot, and the header if one was sent."""

    timestamp_us: int | None
    slots: tuple[tuple[float, ...], ...]
    header: ResponseHeader | None = None


@dataclass(slots=True)
class StreamStats:
    """Counters of the streaming decoder; every byte it drops is in one of them."""

    bytes_in: int = 0
    frames: int = 0
    skipped_bytes: int = 0  # bytes discarded while searching for a packet boundary
    resyncs: int = 0  # times a valid packet was found again after losing the boundary
    checksum_errors: int = 0  # candidate in sync with a sound header whose data checksum fails
    header_errors: int = 0  # candidate in sync whose success/echo/id/length fields are wrong
    implausible: int = 0  # candidate in sync whose values are non-finite or out of range
    lost_packets: int = 0  # packets missing by the timestamps across a resync (dropped bytes)
    inserted_bytes: int = 0  # skipped bytes across a resync with no packet missing (garbage)

    @property
    def errors(self) -> int:
        return self.checksum_errors + self.header_errors + self.implausible


class StreamDecoder:
    """Incremental decoder of a binary slot stream, built for one slot set and one header setting.

    Bytes go in by `receive_data` in chunks of any size; `next_event` returns a `Frame` or
    `NEED_DATA`. A candidate packet is accepted only when every header field present is consistent
    (success 0, echo 0xFF, logical ID 0xFE, length, checksum) and every value is finite and within the
    command's plausible bound; otherwise the decoder slides one byte and counts why. Work is
    O(bytes processed): each start offset is examined once, and consumed bytes are dropped in bulk.
    A stream with no header has no framing at all, so resync there rests on plausibility alone.
    """

    def __init__(self, slots: Sequence[int], header_flags: int = 0):
        self.slots = validate_slots(pad_slots(slots))
        self.flags = int(header_flags)
        active = [BY_NUMBER[s] for s in self.slots if s != EMPTY_SLOT]
        if not active:
            raise LocalProtocolError("a stream needs at least one non-empty slot")
        self._hfields = [name for name, _ in header_fields(self.flags)]
        self._hsize = header_size(self.flags)
        data_fmt = stream_format(self.slots)
        self._dsize = struct.calcsize(">" + data_fmt)
        self.packet_size = self._hsize + self._dsize
        self._struct = struct.Struct(">" + header_format(self.flags) + data_fmt)
        nh = len(self._hfields)
        self._nh = nh
        # Slot value index ranges into the flat unpacked tuple, and per-value bounds.
        self._ranges: list[tuple[int, int]] = []
        bounds: list[float] = []
        i = nh
        for cmd in active:
            n = len(cmd.out_fields)
            self._ranges.append((i, i + n))
            bounds.extend([cmd.bound] * n)
            i += n
        self._bounds = tuple(bounds)
        self._idx = {name: k for k, name in enumerate(self._hfields)}
        self._buf = bytearray()
        self._pos = 0
        self._in_sync = True
        self._last_ts: int | None = None
        self._last_dt: int | None = None
        self._skipped_since_sync = 0
        self.stats = StreamStats()

    def receive_data(self, data: bytes | bytearray | memoryview) -> None:
        self.stats.bytes_in += len(data)
        if self._pos > 4096:  # drop consumed bytes in bulk: amortised O(1) per byte
            del self._buf[: self._pos]
            self._pos = 0
        self._buf += data

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """receive_data, then every complete frame."""
        self.receive_data(data)
        frames = []
        while (ev := self.next_event()) is not NEED_DATA:
            frames.append(ev)
        return frames

    def pending(self) -> int:
        """Bytes received but not yet decoded."""
        return len(self._buf) - self._pos

    def next_event(self) -> Frame | _NeedData:
        buf, size, unpack = self._buf, self.packet_size, self._struct.unpack_from
        stats = self.stats
        while len(buf) - self._pos >= size:
            pos = self._pos
            vals = unpack(buf, pos)
            why = self._reject(vals, buf, pos)
            if why is None:
                self._pos = pos + size
                return self._accept(vals)
            if self._in_sync:
                setattr(stats, why, getattr(stats, why) + 1)
                self._in_sync = False
            self._pos = pos + 1
            stats.skipped_bytes += 1
            self._skipped_since_sync += 1
        return NEED_DATA

    def _reject(self, vals: tuple, buf: bytearray, pos: int) -> str | None:
        idx = self._idx
        if idx:
            k = idx.get("success")
            if k is not None and vals[k] != 0:
                return "header_errors"
            k = idx.get("echo")
            if k is not None and vals[k] != STREAM_ECHO:
                return "header_errors"
            k = idx.get("logical_id")
            if k is not None and vals[k] != WIRED_LOGICAL_ID:
                return "header_errors"
            k = idx.get("length")
            if k is not None and vals[k] != self._dsize:
                return "header_errors"
            k = idx.get("checksum")
            if k is not None and vals[k] != sum(buf[pos + self._hsize : pos + self.packet_size]) & 0xFF:
                return "checksum_errors"
        nh = self._nh
        for v, b in zip(vals[nh:], self._bounds):
            if not -b <= v <= b:  # False for NaN too
                return "implausible"
        return None

    def _accept(self, vals: tuple) -> Frame:
        stats = self.stats
        stats.frames += 1
        header = ResponseHeader(**dict(zip(self._hfields, vals))) if self._nh else None
        ts = header.timestamp_us if header is not None else None
        if not self._in_sync or self._skipped_since_sync:
            stats.resyncs += 1
            self._classify_resync(ts)
            self._in_sync = True
            self._skipped_since_sync = 0
        elif ts is not None and self._last_ts is not None:
            self._last_dt = (ts - self._last_ts) % TIMESTAMP_MODULUS
        if ts is not None:
            self._last_ts = ts
        slots = tuple(vals[a:b] for a, b in self._ranges)
        return Frame(ts, slots, header)

    def _classify_resync(self, ts: int | None) -> None:
        """Were the skipped bytes a truncated packet (one missing by the timestamps) or garbage?"""
        skipped = self._skipped_since_sync
        if ts is None or self._last_ts is None or not self._last_dt:
            return
        gap = (ts - self._last_ts) % TIMESTAMP_MODULUS
        missing = max(0, round(gap / self._last_dt) - 1)
        if missing:
            self.stats.lost_packets += missing
        else:
            self.stats.inserted_bytes += skipped


# --------------------------------------------------------------------------------------------
# Device side: parsing host commands and encoding replies.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Request:
    """A complete, valid command as the device received it."""

    command: Command
    args: tuple[Value, ...]
    header: bool  # 0xF9 or ';': reply with the response header
    ascii: bool


@dataclass(slots=True)
class DeviceStats:
    commands: int = 0
    checksum_errors: int = 0  # binary packets ignored for a bad checksum (Manual §4.1.1)
    unknown_commands: int = 0  # command bytes not in the table: ignored [UNCONFIRMED]
    bad_arguments: int = 0  # ASCII lines with the wrong parameter count: ignored (Manual §4.2.2)
    stray_bytes: int = 0  # bytes outside any packet or line


_ASCII_LEGAL = frozenset(b":;,.0123456789- \n\b")


@dataclass
class DeviceParserOptions:
    """Behaviour protocols.md marks [UNCONFIRMED], as knobs with the documented defaults."""

    cr_in_ascii: str = "ignore"  # 'ignore' a '\r' inside an ASCII line, or 'reject' the line
    max_ascii_line: int = 256


class DeviceParser:
    """What the sensor's firmware does with incoming bytes: typed `Request`s, the rest counted."""

    def __init__(self, options: DeviceParserOptions | None = None):
        self.options = options or DeviceParserOptions()
        self.stats = DeviceStats()
        self._buf = bytearray()
        self._pos = 0

    def receive_data(self, data: bytes) -> None:
        if self._pos:
            del self._buf[: self._pos]
            self._pos = 0
        self._buf += data

    def next_event(self) -> Request | _NeedData:
        buf = self._buf
        while self._pos < len(buf):
            start = buf[self._pos]
            if start in (START_BINARY, START_BINARY_HEADER):
                ev = self._binary()
            elif start in (START_ASCII, START_ASCII_HEADER):
                ev = self._ascii()
            else:
                self.stats.stray_bytes += 1
                self._pos += 1
                continue
            if ev is NEED_DATA:
                return NEED_DATA
            if ev is not None:
                self.stats.commands += 1
                return ev
        return NEED_DATA

    def _binary(self) -> Request | _NeedData | None:
        buf, pos = self._buf, self._pos
        if len(buf) - pos < 2:
            return NEED_DATA
        cmd = BY_NUMBER.get(buf[pos + 1])
        if cmd is None:
            self.stats.unknown_commands += 1
            self._pos += 2
            return None
        end = pos + 2 + cmd.in_len + 1
        if len(buf) < end:
            return NEED_DATA
        data = bytes(buf[pos + 2 : end - 1])
        if checksum(bytes([cmd.number]) + data) != buf[end - 1]:
            self.stats.checksum_errors += 1
            self._pos = end  # the whole packet is ignored
            return None
        self._pos = end
        return Request(cmd, unpack_values(cmd.in_fmt, data), buf[pos] == START_BINARY_HEADER, False)

    def _ascii(self) -> Request | _NeedData | None:
        buf, pos = self._buf, self._pos
        end = buf.find(b"\n", pos)
        if end < 0:
            if len(buf) - pos > self.options.max_ascii_line:
                self.stats.stray_bytes += len(buf) - pos
                self._pos = len(buf)
                return None
            return NEED_DATA
        raw = bytes(buf[pos + 1 : end])
        self._pos = end + 1
        header = buf[pos] == START_ASCII_HEADER
        chars: list[int] = []
        for b in raw:
            if b == 0x08:  # backspace edits the line being typed
                if chars:
                    chars.pop()
            elif b == 0x0D:
                if self.options.cr_in_ascii == "reject":
                    self.stats.bad_arguments += 1
                    return None
            elif b in _ASCII_LEGAL:
                chars.append(b)
            else:
                self.stats.bad_arguments += 1
                return None
        parts = [p for p in bytes(chars).decode("ascii").replace(" ", ",").split(",") if p != ""]
        try:
            cmd = BY_NUMBER[int(parts[0])]
        except (IndexError, ValueError, KeyError):
            self.stats.unknown_commands += 1
            return None
        fields = cmd.in_fields
        if len(parts) - 1 != len(fields):
            self.stats.bad_arguments += 1
            return None
        try:
            args = tuple(float(p) if code == "f" else int(float(p)) for code, p in zip(fields, parts[1:]))
            pack_values(cmd.in_fmt, args)
        except (ValueError, LocalProtocolError):
            self.stats.bad_arguments += 1
            return None
        return Request(cmd, args, header, True)


def encode_reply(
    request: Request,
    values: Sequence[Value],
    header_flags: int,
    *,
    out_fmt: str | None = None,
    success: int = 0,
    timestamp_us: int = 0,
    serial: int = 0,
    ascii_empty_line: bool = False,
) -> bytes:
    """Device reply to `request`: header if asked for, then the payload, binary or ASCII.

    A command with no output and no header sends nothing: in binary by the table, in ASCII by field
    reports [UNCONFIRMED]; `ascii_empty_line` switches to an empty CRLF line instead.
    """
    fmt = request.command.out_fmt if out_fmt is None else out_fmt
    flags = header_flags if request.header else 0
    if request.ascii:
        data = format_ascii_values(fmt, values) if fmt else ""
        wire = (data + "\r\n").encode("ascii") if data else b""
        if not flags:
            return wire if (data or ascii_empty_line) else b""
        hdr = make_header(flags, wire, success=success, timestamp_us=timestamp_us, echo=request.command.number, serial=serial)
        text = encode_header_ascii(flags, hdr)
        return (text + ("," + data if data else "") + "\r\n").encode("ascii")
    payload = pack_values(fmt, values) if fmt else b""
    if not flags:
        return payload
    hdr = make_header(flags, payload, success=success, timestamp_us=timestamp_us, echo=request.command.number, serial=serial)
    return encode_header(flags, hdr) + payload


def encode_stream_packet(
    slots: Sequence[int],
    values: Sequence[Sequence[float]],
    header_flags: int,
    *,
    timestamp_us: int = 0,
    serial: int = 0,
) -> bytes:
    """One streamed packet: header (echo 0xFF) if `header_flags`, then the slot outputs in order."""
    fmt = stream_format(slots)
    flat = [v for slot in values for v in slot]
    payload = struct.pack(">" + fmt, *flat)
    if not header_flags:
        return payload
    hdr = make_header(header_flags, payload, timestamp_us=timestamp_us, echo=STREAM_ECHO, serial=serial)
    return encode_header(header_flags, hdr) + payload


def encode_stream_ascii(slots: Sequence[int], values: Sequence[Sequence[float]]) -> bytes:
    """ASCII stream line as field reports describe it: slot values comma-joined, CRLF [UNCONFIRMED]."""
    fmt = stream_format(slots)
    flat = [v for slot in values for v in slot]
    return (format_ascii_values(fmt, flat) + "\r\n").encode("ascii")

