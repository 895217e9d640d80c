"""Lynxmotion SSC-32 / SSC-32U servo controller protocol, sans-I/O.

Host side: encoders for group moves, offsets, discrete and byte outputs, STOP and the queries, and
decoders for their replies. Device side: `DeviceParser`, the firmware's reading of the byte stream.
Sources: *Lynxmotion SSC-32U USB Servo Controller Board — Electronics Guide* V1.1 (2015) p.24–39 and
Lynxmotion staff answers on the RobotShop forum; docs/protocols.md records how gspd reads them.

Syntax (Guide p.24–25): plain ASCII, not case sensitive, spaces, tabs and LF ignored, every command
ends with CR; ESC before the CR discards the line. Only queries reply.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

from .errors import LocalProtocolError

CR = b"\r"
ESC = 0x1B
CHANNELS = 32  # channels 0–31 (Guide p.24)
PULSE_MIN_US = 500  # documented pulse range (Guide p.24)
PULSE_MAX_US = 2500
PULSE_CENTER_US = 1500
OFFSET_MAX_US = 100  # PO range ±100 µs (Guide p.26)
# SSC-32U registers (User Guide p.37, V2 firmware): R0 enables the start-up settings: bit 0 the start-up
# string, bit 2 the start-up pulse offsets R32 + channel (as if PO were sent at power-on), bit 3 the
# initial pulse widths; bit 15 disables them all
R_ENABLE, R_OFFSET0 = 0, 32
ENABLE_STRING, ENABLE_OFFSETS, ENABLE_PULSES, ENABLE_NONE = 1 << 0, 1 << 2, 1 << 3, 1 << 15
TIME_MAX_MS = 65535  # T field maximum (Guide p.24)
QP_RESOLUTION_US = 10  # QP replies pulse/10 in one byte (Guide p.33)
DIGITAL_PINS = "ABCDEF"  # E, F exist on the SSC-32U only
ANALOG_PINS = "ABCDEFGH"  # VE–VH on the SSC-32U only
ANALOG_FULL_SCALE_V = 5.0  # volts = value × 5/256 (Guide p.34)
MOTION_DONE = ord(".")  # Q reply: 0x2E done, 0x2B moving (Guide p.33)
MOTION_MOVING = ord("+")


# --------------------------------------------------------------------------------------------
# Host side: encoders. They refuse what the board would misread (ch > 31, pulses outside the range).
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Move:
    channel: int
    pulse_us: int
    speed_us_per_s: int | None = None


def _check_channel(ch: int) -> int:
    if not 0 <= ch < CHANNELS:
        raise LocalProtocolError(f"SSC-32 channel {ch} outside 0..{CHANNELS - 1}")
    return int(ch)


def encode_group_move(moves: Iterable[Move], time_ms: int | None = None) -> bytes:
    """`#<ch>P<pw>[S<spd>]… [T<ms>]\\r` (Guide p.24–26); one T for the whole group."""
    parts = []
    for m in moves:
        ch = _check_channel(m.channel)
        pw = int(m.pulse_us)
        if not PULSE_MIN_US <= pw <= PULSE_MAX_US:
            raise LocalProtocolError(f"pulse {pw} µs on channel {ch} outside {PULSE_MIN_US}..{PULSE_MAX_US}")
        part = f"#{ch}P{pw}"
        if m.speed_us_per_s is not None:
            if m.speed_us_per_s <= 0:
                raise LocalProtocolError(f"speed {m.speed_us_per_s} µs/s must be positive")
            part += f"S{int(m.speed_us_per_s)}"
        parts.append(part)
    if not parts:
        raise LocalProtocolError("a group move needs at least one channel")
    if time_ms is not None:
        if not 0 < time_ms <= TIME_MAX_MS:
            raise LocalProtocolError(f"move time {time_ms} ms outside 1..{TIME_MAX_MS}")
        parts.append(f"T{int(time_ms)}")
    return ("".join(parts)).encode("ascii") + CR


def encode_pulses(pulses_us: Mapping[int, int] | Sequence[int], time_ms: int | None = None) -> bytes:
    """Group move from {channel: pulse} or a per-channel sequence (channel = index)."""
    items = pulses_us.items() if isinstance(pulses_us, Mapping) else enumerate(pulses_us)
    return encode_group_move((Move(ch, pw) for ch, pw in items), time_ms)


def encode_off(channels: Iterable[int]) -> bytes:
    """`#<ch>P0…\\r`: pulse train off, servo limp (staff-confirmed, undocumented)."""
    return "".join(f"#{_check_channel(c)}P0" for c in channels).encode("ascii") + CR


def encode_offsets(offsets_us: Mapping[int, int]) -> bytes:
    """`#<ch>PO<off>…\\r`, offsets within ±100 µs (Guide p.26)."""
    parts = []
    for ch, off in offsets_us.items():
        if not -OFFSET_MAX_US <= off <= OFFSET_MAX_US:
            raise LocalProtocolError(f"offset {off} µs on channel {ch} outside ±{OFFSET_MAX_US}")
        parts.append(f"#{_check_channel(ch)}PO{int(off)}")
    return "".join(parts).encode("ascii") + CR


def encode_levels(levels: Mapping[int, bool]) -> bytes:
    """`#<ch>H #<ch>L…\\r`: discrete outputs high/low (Guide p.32)."""
    return "".join(f"#{_check_channel(ch)}{'H' if hi else 'L'}" for ch, hi in levels.items()).encode("ascii") + CR


def encode_byte_output(bank: int, value: int) -> bytes:
    """`#<bank>:<value>\\r`, bank 0–3, value 0–255 (Guide p.32)."""
    if not 0 <= bank <= 3 or not 0 <= value <= 255:
        raise LocalProtocolError(f"byte output bank {bank} (0..3) value {value} (0..255)")
    return f"#{bank}:{value}".encode("ascii") + CR


def encode_stop(channel: int) -> bytes:
    return f"STOP {_check_channel(channel)}".encode("ascii") + CR


def encode_query_motion() -> bytes:
    return b"Q" + CR


def encode_query_pulses(channels: Iterable[int]) -> bytes:
    """`QP<ch>…\\r`: one reply byte per channel, pulse/10 (Guide p.33)."""
    chans = [_check_channel(c) for c in channels]
    if not chans:
        raise LocalProtocolError("QP needs at least one channel")
    return "".join(f"QP{c}" for c in chans).encode("ascii") + CR


def encode_version() -> bytes:
    return b"VER" + CR


def encode_read_register(register: int) -> bytes:
    """`R<r>\\r`: the register's value as ASCII digits and CR (SSC-32U User Guide p.37, V2 firmware)."""
    if not 0 <= register <= 255:
        raise LocalProtocolError(f"register {register} (0..255)")
    return f"R{register}".encode("ascii") + CR


def encode_read_digital(pins: str, *, latching: bool = False) -> bytes:
    """`A B…\\r` (or `AL BL…`): one ASCII '0'/'1' per pin, no CR (Guide p.33)."""
    _check_pins(pins, DIGITAL_PINS)
    suffix = "L" if latching else ""
    return " ".join(p + suffix for p in pins).encode("ascii") + CR


def encode_read_analog(pins: str) -> bytes:
    """`VA VB…\\r`: one binary byte per pin (Guide p.34)."""
    _check_pins(pins, ANALOG_PINS)
    return " ".join("V" + p for p in pins).encode("ascii") + CR


def _check_pins(pins: str, allowed: str) -> None:
    if not pins or len(pins) > 8 or any(p not in allowed for p in pins):
        raise LocalProtocolError(f"pins {pins!r}: 1..8 of {allowed}")


def encode_cancel() -> bytes:
    """ESC, space, CR: what the ROS driver sends to discard a partly sent line."""
    return bytes([ESC]) + b" " + CR


# --------------------------------------------------------------------------------------------
# Host side: reply decoders (replies have no framing: the caller knows how many bytes to read).
# --------------------------------------------------------------------------------------------


def decode_motion(reply: bytes) -> bool:
    """Q reply -> True while a move is in progress."""
    if reply == b"+":
        return True
    if reply == b".":
        return False
    raise ValueError(f"Q reply must be '.' or '+', got {reply!r}")


def decode_pulses(reply: bytes) -> list[int]:
    """QP reply bytes -> pulse widths in µs (10 µs resolution)."""
    return [b * QP_RESOLUTION_US for b in reply]


def _last_line(reply: bytes) -> str:
    """The text of a CR-terminated reply's last line (what came before it on the line is stale)."""
    return reply.decode("ascii", "replace").rstrip("\r").split("\r")[-1]


def decode_version(reply: bytes) -> str:
    """VER reply, CR-terminated, no LF (Guide; forum reports): the version text."""
    if not reply.endswith(CR):
        raise ValueError(f"VER reply must end with CR, got {reply!r}")
    return _last_line(reply)


def decode_register(reply: bytes) -> int:
    """`R<r>` reply, CR-terminated: the value (ValueError when it is not a signed integer)."""
    text = _last_line(reply).strip()
    if not re.fullmatch(r"[-+]?\d{1,6}", text):
        raise ValueError(f"register reply must be a signed integer and CR, got {reply!r}")
    return int(text)


def decode_digital(reply: bytes) -> list[bool]:
    if any(c not in b"01" for c in reply):
        raise ValueError(f"digital reply must be '0'/'1' characters, got {reply!r}")
    return [c == ord("1") for c in reply]


def decode_analog(reply: bytes) -> list[float]:
    """Analog bytes -> volts (value × 5/256, Guide p.34)."""
    return [b * ANALOG_FULL_SCALE_V / 256.0 for b in reply]


# --------------------------------------------------------------------------------------------
# Device side: the firmware's parser.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ChannelMove:
    channel: int
    pulse_us: int  # after clamping; 0 = output off
    speed_us_per_s: int | None


@dataclass(frozen=True, slots=True)
class GroupMove:
    moves: tuple[ChannelMove, ...]
    time_ms: int | None


@dataclass(frozen=True, slots=True)
class SetOffsets:
    offsets: tuple[tuple[int, int], ...]


@dataclass(frozen=True, slots=True)
class SetLevels:
    levels: tuple[tuple[int, bool], ...]


@dataclass(frozen=True, slots=True)
class SetByteOutput:
    bank: int
    value: int


@dataclass(frozen=True, slots=True)
class Stop:
    channel: int


@dataclass(frozen=True, slots=True)
class QueryMotion:
    pass


@dataclass(frozen=True, slots=True)
class QueryPulses:
    channels: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class QueryVersion:
    pass


@dataclass(frozen=True, slots=True)
class ReadDigital:
    pins: tuple[tuple[str, bool], ...]  # (pin, latching)


@dataclass(frozen=True, slots=True)
class ReadAnalog:
    pins: str


@dataclass(frozen=True, slots=True)
class ReadRegister:
    register: int


@dataclass(frozen=True, slots=True)
class WriteRegister:
    register: int
    value: int


@dataclass(frozen=True, slots=True)
class RestoreDefaults:
    pass


DeviceCommand = (
    GroupMove | SetOffsets | SetLevels | SetByteOutput | Stop | QueryMotion | QueryPulses | QueryVersion
    | ReadDigital | ReadAnalog | ReadRegister | WriteRegister | RestoreDefaults
)


@dataclass
class DeviceParserOptions:
    """Behaviour protocols.md marks [UNCONFIRMED], as knobs with the documented defaults."""

    high_channels: str = "alias"  # ch > 31: 'alias' (ch mod 32, forum report) or 'ignore'
    clamp_low: bool = True  # P1–P499 -> 500 (staff test on the original SSC-32)
    clamp_high: bool = True  # P2501+ -> 2500
    mixed_groups: str = "ignore"  # a line mixing command types: 'ignore' it, or run its 'first' type
    max_line: int = 512  # a line longer than this is discarded [UNCONFIRMED buffer size]


@dataclass(slots=True)
class DeviceStats:
    lines: int = 0
    commands: int = 0
    cancelled: int = 0  # lines discarded by ESC
    ignored: int = 0  # lines the firmware would not act on (unparsable, mixed, bad channel)
    clamped: int = 0  # pulses clamped into 500..2500
    overflows: int = 0  # lines longer than max_line


_END_RE = re.compile(rb"[\r\x1b]")  # what ends a line: CR runs it, ESC discards it
_IGNORED = b" \t\n"  # skipped wherever they are (Guide p.24)
_MOVE_RE = re.compile(r"#(\d+)(?:P(?!O)(\d+)(?:S(\d+))?|PO(-?\d+)|(H)|(L)|:(\d+))")
_T_RE = re.compile(r"T(\d+)")
_TOKEN_RE = re.compile(r"VER|STOP(\d+)|RDFLT|QP(\d+)|Q|V([A-H])|([A-F])(L?)|R(\d+)(?:=(-?\d+))?")


class DeviceParser:
    """Bytes from the host -> device commands, one CR-terminated line at a time."""

    def __init__(self, options: DeviceParserOptions | None = None):
        self.options = options or DeviceParserOptions()
        self.stats = DeviceStats()
        self._line = bytearray()
        self._events: list[DeviceCommand] = []

    def receive_data(self, data: bytes) -> None:
        """Byte by byte as the firmware reads them: CR ends a line, ESC discards it, spaces, tabs and
        line feeds are ignored (Guide p.24), and a byte past `max_line` discards the line (itself
        with it). Taken a run of bytes at a time: one string per tick at 200 Hz in the lockstep rig."""
        data = bytes(data)
        pos, n = 0, len(data)
        while pos < n:
            m = _END_RE.search(data, pos)
            end = n if m is None else m.start()
            if end > pos:
                self._append(data[pos:end].translate(None, _IGNORED))
            if m is None:
                break
            if data[end] == 0x0D:
                self.stats.lines += 1
                line = self._line.decode("ascii", "replace").upper()
                self._line.clear()
                ev = self._parse(line)
                if ev is not None:
                    self.stats.commands += 1
                    self._events.append(ev)
            else:
                self.stats.cancelled += 1
                self._line.clear()
            pos = end + 1

    def _append(self, run: bytes) -> None:
        """Bytes of a line (no CR, ESC or ignored byte among them), with the overflow rule."""
        limit = self.options.max_line
        while run:
            room = limit - len(self._line)
            if len(run) <= room:
                self._line += run
                return
            self._line += run[:max(room, 0)]
            self.stats.overflows += 1  # the byte that found the line full: line and byte are gone
            self._line.clear()
            run = run[max(room, 0) + 1:]

    def next_event(self) -> DeviceCommand | None:
        return self._events.pop(0) if self._events else None

    def events(self) -> list[DeviceCommand]:
        out, self._events = self._events, []
        return out

    def _channel(self, ch: int) -> int | None:
        if ch < CHANNELS:
            return ch
        return ch % CHANNELS if self.options.high_channels == "alias" else None

    def _ignore(self) -> None:
        self.stats.ignored += 1

    def _parse(self, line: str) -> DeviceCommand | None:
        if not line:
            return None
        if line.startswith("#"):
            return self._parse_hash(line)
        return self._parse_tokens(line)

    def _clamp(self, pw: int) -> int:
        if pw == 0:
            return 0
        if pw < PULSE_MIN_US and self.options.clamp_low:
            self.stats.clamped += 1
            return PULSE_MIN_US
        if pw > PULSE_MAX_US and self.options.clamp_high:
            self.stats.clamped += 1
            return PULSE_MAX_US
        return pw

    def _parse_hash(self, line: str) -> DeviceCommand | None:
        pos, kinds, items, time_ms = 0, [], [], None
        while pos < len(line):
            m = _MOVE_RE.match(line, pos)
            if m:
                ch = self._channel(int(m.group(1)))
                if m.group(2) is not None:
                    kind = "move"
                    spd = int(m.group(3)) if m.group(3) else None
                    item = (ch, self._clamp(int(m.group(2))), spd)
                elif m.group(4) is not None:
                    kind, item = "offset", (ch, max(-OFFSET_MAX_US, min(OFFSET_MAX_US, int(m.group(4)))))
                elif m.group(5) or m.group(6):
                    kind, item = "level", (ch, bool(m.group(5)))
                else:
                    kind, item = "byte", (int(m.group(1)), int(m.group(7)))
                if ch is None and kind != "byte":
                    self._ignore()
                    return None
                kinds.append(kind)
                items.append(item)
                pos = m.end()
                continue
            m = _T_RE.match(line, pos)
            if m:
                time_ms = min(int(m.group(1)), TIME_MAX_MS)  # several T: last wins [UNCONFIRMED]
                pos = m.end()
                continue
            self._ignore()
            return None
        if not kinds:
            self._ignore()
            return None
        if len(set(kinds)) > 1:
            if self.options.mixed_groups != "first":
                self._ignore()
                return None
            keep = kinds[0]
            items = [it for k, it in zip(kinds, items) if k == keep]
            kinds = [keep]
        kind = kinds[0]
        if kind == "move":
            return GroupMove(tuple(ChannelMove(c, p, s) for c, p, s in items), time_ms)
        if kind == "offset":
            return SetOffsets(tuple(items))
        if kind == "level":
            return SetLevels(tuple(items))
        bank, value = items[-1]
        if not 0 <= bank <= 3 or not 0 <= value <= 255:
            self._ignore()
            return None
        return SetByteOutput(bank, value)

    def _parse_tokens(self, line: str) -> DeviceCommand | None:
        pos, found = 0, []
        while pos < len(line):
            m = _TOKEN_RE.match(line, pos)
            if not m:
                self._ignore()
                return None
            found.append(m)
            pos = m.end()
        first = found[0].group(0)
        if len(found) == 1:
            m = found[0]
            if first == "VER":
                return QueryVersion()
            if first == "RDFLT":
                return RestoreDefaults()
            if first == "Q":
                return QueryMotion()
            if m.group(1) is not None:
                ch = self._channel(int(m.group(1)))
                return Stop(ch) if ch is not None else self._ignore()
            if m.group(6) is not None:
                reg = int(m.group(6))
                return WriteRegister(reg, int(m.group(7))) if m.group(7) is not None else ReadRegister(reg)
        if all(m.group(2) is not None for m in found):
            chans = [self._channel(int(m.group(2))) for m in found]
            if any(c is None for c in chans):
                return self._ignore()
            return QueryPulses(tuple(chans))
        if all(m.group(3) is not None for m in found) and len(found) <= 8:
            return ReadAnalog("".join(m.group(3) for m in found))
        if all(m.group(4) is not None for m in found) and len(found) <= 8:
            return ReadDigital(tuple((m.group(4), m.group(5) == "L") for m in found))
        return self._ignore()


def encode_pulse_reply(pulses_us: Sequence[float]) -> bytes:
    """QP reply: one byte per channel, pulse/10 truncated (1500 µs -> 0x96)."""
    return bytes(max(0, min(255, int(p) // QP_RESOLUTION_US)) for p in pulses_us)


def encode_version_reply(version: str) -> bytes:
    return version.encode("ascii") + CR


def encode_motion_reply(moving: bool) -> bytes:
    return bytes([MOTION_MOVING if moving else MOTION_DONE])


def encode_digital_reply(levels: Sequence[bool]) -> bytes:
    return bytes(ord("1") if lv else ord("0") for lv in levels)


def encode_analog_reply(volts: Sequence[float]) -> bytes:
    return bytes(max(0, min(255, int(v * 256.0 / ANALOG_FULL_SCALE_V))) for v in volts)
