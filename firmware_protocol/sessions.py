"""Device start-up sessions, sans-I/O: what to send, how long to settle, which reply to expect.

A session is a list of steps. A driver writes a step's bytes, waits its settle time (discarding what
arrives: a leftover stream), then feeds received bytes until the step's reply parses or its timeout
passes. The session keeps no clock and touches no port, so the daemon (non-blocking, one poll a
tick) and the lockstep rig (simulated time) drive the very same hand-shake (`gspd.io.links`,
`gspd.closedloop`).

YEI 3-Space start-up (3-Space Manual §4; the order of the vendor's Python API
`threespace_api.py`): stop a leftover stream (`F7 56 56`), settle and flush, read the firmware,
hardware and serial strings, set the response header, the stream slots and timing, optionally tare,
read the header back (committed settings can refuse it), then start the stream with a headed 0x55.
The settings that decide what the output means (the Euler decomposition, the axis directions, the
offset orientation) are read first, set to gspd's and read back: a sensor a lab once set up with
the vendor's suite and committed would otherwise be read in another frame (the double loops swung
by 36-44 deg RMS on a virtual sensor with one axis negated).
SSC-32: ESC discards a partly sent line (what the ROS driver sends first), then `VER` must answer
with a CR-terminated line of text (an unpowered logic side does not answer: Lynxmotion SSC-32U User
Guide, "VER"; a YEI's binary stream has CR bytes too, and is not text).

A port that answers nothing its device would is probed for the other device (`ahrs_probe`,
`ssc32_probe`): two USB serial adapters swap their names when plugged in the other order.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from datetime import datetime
from typing import Callable

from . import ssc32, yei3space as yei
from .errors import RemoteProtocolError

# The vendor's Python API (threespace_api / threespace_utils) refuses firmware dated before this,
# and accepts these device types for a USB sensor (hardware string `TSS-<type>`, version last 8).
OLDEST_FIRMWARE = datetime(2013, 8, 8)
USB_TYPES = ("USB", "USB-HH", "MUSB", "MUSB-HH", "USBWT", "USBWT-HH")


def _firmware_date(firmware: str) -> datetime | None:
    """The `%d%b%Y` date a YEI firmware string starts with (3-Space Manual §4.3.7: `08Jan2013K25`)."""
    try:
        return datetime.strptime(firmware[:9], "%d%b%Y")
    except ValueError:
        return None


def identity_problems(firmware: str, hardware: str) -> list[str]:
    """Why the vendor's own software would refuse these identity strings ([] when it accepts them)."""
    out = []
    date = _firmware_date(firmware)
    if date is None:
        out.append(f"firmware {firmware!r} does not start with a %d%b%Y date")
    elif date < OLDEST_FIRMWARE:
        out.append(f"firmware {firmware!r} is dated before 08Aug2013 (the vendor API refuses it)")
    kind = hardware[4:-8].strip() if len(hardware) >= 12 else ""
    if not hardware.startswith("TSS-") or kind not in USB_TYPES:
        out.append(f"hardware {hardware!r} is not 'TSS-<type>' with a USB type ({', '.join(USB_TYPES)}) "
                   "and the version in its last 8 characters")
    return out


class HandshakeFailed(Exception):
    """The device did not answer the start-up as it should; the message says which step."""


class _Reply:
    """Parses one expected reply; `feed` returns the leftover bytes once it has parsed."""

    def feed(self, data: bytes) -> bytes | None:
        raise NotImplementedError


class _YeiReply(_Reply):
    def __init__(self, cmd: int, flags: int, on_reply: Callable[[yei.Reply], None]):
        self.dec = yei.ReplyDecoder(cmd, flags)
        self.on_reply = on_reply
        self.buf = b""

    def feed(self, data: bytes) -> bytes | None:
        """The leftover once the reply parsed (None before); HandshakeFailed when it is wrong."""
        self.buf += data
        if len(self.buf) < self.dec.size:
            return None
        self.dec.receive_data(self.buf[: self.dec.size])
        try:
            ev = self.dec.next_event()
        except RemoteProtocolError as exc:
            raise HandshakeFailed(f"reply to 0x{self.dec.command.number:02X}: {exc}") from None
        self.on_reply(ev)
        return self.buf[self.dec.size:]


class _LineReply(_Reply):
    def __init__(self, terminator: bytes, on_reply: Callable[[bytes], None]):
        self.terminator, self.on_reply, self.buf = terminator, on_reply, b""

    def feed(self, data: bytes) -> bytes | None:
        self.buf += data
        end = self.buf.find(self.terminator)
        if end < 0:
            return None
        self.on_reply(self.buf[: end + len(self.terminator)])
        return self.buf[end + len(self.terminator):]


@dataclass
class Step:
    what: str  # for errors: "firmware version (0xDF)"
    send: bytes = b""
    settle_s: float = 0.0  # after sending, wait this long and discard what arrives
    reply: Callable[[], _Reply] | None = None  # a fresh parser of the expected reply
    timeout_s: float = 0.5
    # no reply is no failure: this is called, and the session goes on unless it returns a reason to fail
    on_silence: Callable[[], str] | None = None


@dataclass
class Session:
    """Steps run in order; `state` is "busy", "done" or "failed" (then `error` says why)."""

    steps: list[Step]
    state: str = "busy"
    error: str = ""
    leftover: bytes = b""  # bytes after the last reply (a stream's first frames)
    index: int = 0
    _parser: _Reply | None = field(default=None, repr=False)

    @property
    def step(self) -> Step:
        return self.steps[self.index]

    def settled(self) -> None:
        """The settle time is over: now expect the reply (or go on)."""
        if self.step.reply is None:
            self._advance(b"")
        else:
            self._parser = self.step.reply()

    def receive(self, data: bytes) -> None:
        if self.state != "busy" or self._parser is None or not data:
            return
        try:
            rest = self._parser.feed(data)
        except HandshakeFailed as exc:
            self.fail(str(exc))
            return
        if rest is not None:
            self._advance(rest)

    def expire(self) -> None:
        """The driver saw the step's timeout pass with no whole reply."""
        if self.step.on_silence is not None:
            why = self.step.on_silence()
            if why:
                self.fail(why)
            else:
                self._advance(b"")
            return
        self.fail(f"no reply to {self.step.what} within {self.step.timeout_s} s")

    def fail(self, reason: str) -> None:
        self.state, self.error = "failed", reason

    def _advance(self, rest: bytes) -> None:
        self._parser = None
        if self.state != "busy":
            return
        self.index += 1
        if self.index == len(self.steps):
            self.state, self.leftover = "done", rest
        # Bytes after a reply but before the next step's are stale: a session never pipelines.


# What gspd reads the AHRS's output as, set at every start-up (volatile: the flash keeps what the lab
# committed). gspd's angles are the default YXZ decomposition (3-Space Manual, command 16: code 5); its
# rates are the corrected gyro on the natural axes (command 116: code 0), which the Euler angles keep
# whatever the remapping (Manual §3.1.8), so any other code would make the two disagree; and its
# attitude is the tared one with no offset orientation (commands 19-22), whose rotation the gyro does
# not share either.
EULER_ORDER_YXZ = 5
NATURAL_AXES = 0
# The orientation filter (command 123): Kalman, the factory's, whose accuracy, noise and latency the
# design model takes (seed 003 Table 3); IMU mode outputs no orientation at all, and read as it is the
# loop held a still attitude while the base swung the camera. Set only when it is not Kalman already:
# setting it restarts the filter, which must settle before a tare.
KALMAN = 1
# ±2000 °/s, the factory's (command 125 code 2): the servos slew at up to 375-857 °/s (seed 003 Table 2)
# and the base adds its own, so a narrower range committed by other software clips the rates the loop reads
GYRO_RANGE = 2


@dataclass
class AhrsIdentity:
    firmware: str = ""
    hardware: str = ""
    serial: int = 0
    # the settings the sensor started with (its committed ones), before the session set gspd's
    euler_order: int | None = None
    axis_directions: int | None = None
    offset: tuple | None = None
    filter_mode: int | None = None
    compass: int | None = None  # command 142's reading before the session set ahrs.compass
    compass_wanted: int = 1
    gyro_range: int | None = None  # command 154's reading (a code of yei.GYRO_RANGES_DPS)

    def overridden(self) -> list[str]:
        """The committed settings this session replaced, in words ([] when they were gspd's already)."""
        out = []
        if self.euler_order not in (None, EULER_ORDER_YXZ):
            order = yei.EULER_ORDERS.get(self.euler_order, f"code {self.euler_order}")
            out.append(f"Euler decomposition {order} (command 16 code {self.euler_order}) -> YXZ")
        if self.axis_directions not in (None, NATURAL_AXES):
            out.append(f"axis directions 0x{self.axis_directions:02X} (command 116) -> the natural axes (0)")
        if self.filter_mode not in (None, KALMAN):
            mode = yei.FILTER_MODES.get(self.filter_mode, f"code {self.filter_mode}")
            out.append(f"filter mode {mode} (command 123 code {self.filter_mode}) -> Kalman (1)")
        if self.compass not in (None, self.compass_wanted):
            out.append(f"compass {_on_off(self.compass)} (command 109) -> {_on_off(self.compass_wanted)} (ahrs.compass)")
        if self.gyro_range not in (None, GYRO_RANGE):
            out.append(f"gyro range {_dps(self.gyro_range)} (command 125 code {self.gyro_range}) -> {_dps(GYRO_RANGE)} ({GYRO_RANGE})")
        if self.offset is not None and not _identity_quat(self.offset):
            out.append("an offset orientation (x, y, z, w) = (" + ", ".join(f"{v:.3f}" for v in self.offset)
                       + ") (commands 19-22) -> none")
        return out


def _dps(code: int) -> str:
    return f"±{yei.GYRO_RANGES_DPS[code]:g} °/s" if code in yei.GYRO_RANGES_DPS else "an unknown one"


def _on_off(v: int) -> str:
    return {0: "off", 1: "on"}.get(v, f"code {v}")


def _identity_quat(q) -> bool:
    return abs(abs(q[3]) - 1.0) < 1e-4 and max(abs(v) for v in q[:3]) < 1e-4


def ahrs_startup(interval_us: int, tare: bool, slots: tuple[int, ...], header: int = int(yei.HEADER_GSPD),
                 flush_s: float = 0.1, level: Callable[[tuple[float, ...]], str] | None = None,
                 compass: bool = True) -> tuple[Session, AhrsIdentity]:
    """The YEI 3-Space start-up session and the identity it fills in; `flush_s`: how long a leftover
    stream may take to stop (0.1 s on a real link). With `tare`, `level` judges the untared
    orientation (command 6: x, y, z, w, whatever the Euler order) before the tare: what it returns
    ("" when level enough) fails the hand-shake, since a tare takes the attitude it sees as level.
    `compass` (ahrs.compass): whether the filter takes its heading from the magnetometer (command
    109, set before the tare and read back with command 142). The gyro range is set to the widest
    (command 125, read back with command 154)."""
    ident = AhrsIdentity(compass_wanted=int(compass))
    enc = yei.encode_command

    def text(v) -> str:
        return v.decode("ascii", "replace").strip("\x00 ")

    def set_fw(r): ident.firmware = text(r.values[0])
    def set_hw(r): ident.hardware = r.values[0].decode("ascii", "replace").rstrip("\x00")
    def set_serial(r): ident.serial = int(r.values[0])

    def check_header(r):
        if int(r.values[0]) != header:
            raise HandshakeFailed(f"the response header did not take (reads back 0x{int(r.values[0]):02X}; committed settings?)")

    def started(r):
        pass  # the headed reply parsed: success, echo, length and checksum all sound

    def set_attr(name):
        def on_reply(r):
            setattr(ident, name, tuple(float(v) for v in r.values) if len(r.values) > 1 else int(r.values[0]))
        return on_reply

    def check(what, taken):
        def on_reply(r):
            if not taken(r.values):
                raise HandshakeFailed(f"the {what} did not take (reads back {', '.join(f'{v:g}' for v in r.values)}; "
                                      "a sensor that refuses it cannot be read as gspd reads it)")
        return on_reply

    configure = (enc(0x6D, int(compass)) + enc(0x7D, GYRO_RANGE) + enc(0xDD, header) + enc(0x50, *yei.pad_slots(slots)) + enc(0x52, interval_us, 0xFFFFFFFF, 0)
                 + enc(0x10, EULER_ORDER_YXZ) + enc(0x74, NATURAL_AXES) + enc(0x14))
    if tare:
        configure += enc(0x60)
    configure_step = Step("response header read-back (0xDE)", configure + enc(0xDE), reply=lambda: _YeiReply(0xDE, 0, check_header))

    def set_filter(r):
        ident.filter_mode = int(r.values[0])
        if ident.filter_mode != KALMAN:  # first in the batch: the filter restarts before the tare
            configure_step.send = enc(0x7B, KALMAN) + configure_step.send

    def check_level(r):
        why = level(tuple(float(v) for v in r.values))
        if why:
            raise HandshakeFailed(why)

    leveled = [Step("untared orientation (0x06)", enc(0x06), reply=lambda: _YeiReply(0x06, 0, check_level))] if tare and level else []
    steps = [
        Step("stream stop (0x56)", enc(0x56), settle_s=flush_s),
        Step("firmware version (0xDF)", enc(0xDF), reply=lambda: _YeiReply(0xDF, 0, set_fw)),
        Step("hardware version (0xE6)", enc(0xE6), reply=lambda: _YeiReply(0xE6, 0, set_hw)),
        Step("serial number (0xED)", enc(0xED), reply=lambda: _YeiReply(0xED, 0, set_serial)),
        Step("Euler decomposition order (0x9C)", enc(0x9C), reply=lambda: _YeiReply(0x9C, 0, set_attr("euler_order"))),
        Step("axis directions (0x8F)", enc(0x8F), reply=lambda: _YeiReply(0x8F, 0, set_attr("axis_directions"))),
        Step("offset orientation (0x9F)", enc(0x9F), reply=lambda: _YeiReply(0x9F, 0, set_attr("offset"))),
        Step("filter mode (0x98)", enc(0x98), reply=lambda: _YeiReply(0x98, 0, set_filter)),
        Step("compass enabled state (0x8E)", enc(0x8E), reply=lambda: _YeiReply(0x8E, 0, set_attr("compass"))),
        Step("gyroscope range (0x9A)", enc(0x9A), reply=lambda: _YeiReply(0x9A, 0, set_attr("gyro_range"))),
        *leveled,
        configure_step,
        Step("Euler decomposition order read-back (0x9C)", enc(0x9C),
             reply=lambda: _YeiReply(0x9C, 0, check("Euler decomposition order YXZ", lambda v: int(v[0]) == EULER_ORDER_YXZ))),
        Step("axis directions read-back (0x8F)", enc(0x8F),
             reply=lambda: _YeiReply(0x8F, 0, check("natural axis directions", lambda v: int(v[0]) == NATURAL_AXES))),
        Step("offset orientation read-back (0x9F)", enc(0x9F),
             reply=lambda: _YeiReply(0x9F, 0, check("offset orientation reset", _identity_quat))),
        Step("filter mode read-back (0x98)", enc(0x98),
             reply=lambda: _YeiReply(0x98, 0, check("Kalman filter mode", lambda v: int(v[0]) == KALMAN))),
        Step("compass enabled state read-back (0x8E)", enc(0x8E),
             reply=lambda: _YeiReply(0x8E, 0, check(f"compass {_on_off(int(compass))} (ahrs.compass)", lambda v: int(v[0]) == int(compass)))),
        Step("gyroscope range read-back (0x9A)", enc(0x9A),
             reply=lambda: _YeiReply(0x9A, 0, check(f"gyro range {_dps(GYRO_RANGE)}", lambda v: int(v[0]) == GYRO_RANGE))),
        Step("stream start (0x55)", enc(0x55, header=True), reply=lambda: _YeiReply(0x55, header, started)),
    ]
    return Session(steps), ident


def ahrs_probe(flush_s: float = 0.1) -> tuple[Session, AhrsIdentity]:
    """Is a YEI 3-Space on this port? Stop a stream, then the firmware version (0xDF) must be the
    vendor's `%d%b%Y` date and three characters (3-Space Manual §4.3.7, e.g. `08Jan2013K25`)."""
    ident = AhrsIdentity()

    def set_fw(r):
        text = r.values[0].decode("ascii", "replace").strip("\x00 ")
        if _firmware_date(text) is None:
            raise HandshakeFailed(f"the reply to 0xDF is not a YEI firmware string: {text!r}")
        ident.firmware = text

    steps = [
        Step("stream stop (0x56)", yei.encode_command(0x56), settle_s=flush_s),
        Step("firmware version (0xDF)", yei.encode_command(0xDF), reply=lambda: _YeiReply(0xDF, 0, set_fw)),
    ]
    return Session(steps), ident


@dataclass
class ServoIdentity:
    version: str = ""
    enable: int | None = None  # R0, the SSC-32U's start-up enable register (None: not read)
    offsets_us: dict[int, int] = field(default_factory=dict)  # channel -> its start-up pulse offset (R32 + ch), where enabled
    notes: list[str] = field(default_factory=list)  # what the journal should hear of its start-up settings


# The SSC-32U's V2 firmware (VER "SSC32-V2.50USB") has the start-up registers (ssc32.R_ENABLE); the
# original SSC-32's (VER "SSC32-v2.01XE", ...) has none. A start-up pulse offset shifts every pulse the
# board outputs from what it is sent (PO, Guide p.26).
REGISTER_FIRMWARE = re.compile(r"USB", re.IGNORECASE)


def offset_problem(ident: ServoIdentity, names: dict[int, str]) -> str:
    """Why the board's start-up pulse offsets forbid driving it ("" when there are none): each
    would move every pulse on its channel past the limits the config checks."""
    moved = {ch: us for ch, us in ident.offsets_us.items() if us}
    if not moved:
        return ""
    each = ", ".join(f"{names.get(ch, f'channel {ch}')} (channel {ch}, R{ssc32.R_OFFSET0 + ch}) {us:+d} µs"
                     for ch, us in sorted(moved.items()))
    fix = " and ".join(f"R{ssc32.R_OFFSET0 + ch}=0" for ch in sorted(moved))
    return (f"the SSC-32U adds start-up pulse offsets (R0 = {ident.enable}, bit 2): {each}; every pulse there "
            f"would leave the board that far from what gspd sends and checks against the servos' pulse limits: "
            f"clear them ({fix}, or R0 without bit 2, at the board's baud), then power-cycle it "
            f"(trim a centre with servos.<axis>.center_us instead)")


VERSION_MAX = 64  # characters of a VER reply: the known ones are 12-14 (docs/protocols.md, SSC-32, lists them)


_FIRMWARE_NUMBER = re.compile(r"\d\.\d")  # in every VER reply known (docs/protocols.md): V2.50, 1.06, 2.07


def _version_text(line: bytes) -> str:
    """The VER reply's text; HandshakeFailed when it is not printable ASCII with a firmware number in
    it. A YEI streaming binary frames has CR bytes in them, and now and then the bytes before one
    are printable (a lone ":" was seen): that is no version."""
    text = ssc32.decode_version(line)
    if (not text or len(text) > VERSION_MAX or not all(" " <= c <= "~" for c in text)
            or not _FIRMWARE_NUMBER.search(text)):
        shown = line[:16].hex(" ") + (" …" if len(line) > 16 else "")
        raise HandshakeFailed(f"the reply to VER is not an SSC-32's version text ({len(line)} bytes: {shown})")
    return text


def ssc32_startup(flush_s: float = 0.02, channels: dict[int, str] | None = None) -> tuple[Session, ServoIdentity]:
    """Flush; ESC (a partly sent line is discarded), then `VER` must answer a line of text. With
    `channels` (channel -> its name in errors), an SSC-32U's start-up pulse offsets on them are read
    (R0, then R32 + ch where bit 2 enables them) and any that is not 0 fails the hand-shake
    (`offset_problem`). A board that does not answer a register read is driven, and `notes` says so, as
    it says what else the board does at power-on before gspd drives it."""
    ident = ServoIdentity()
    channels = channels or {}

    def register(r: int, what: str, then: Callable[[int], None], last: bool = False) -> Step:
        """Read R<r> into `then`; `last`: the final offset read, after which the offsets are judged
        (whether it answered or not)."""
        def judged() -> str:
            return offset_problem(ident, channels) if last else ""

        def parsed(line: bytes) -> None:
            try:
                value = ssc32.decode_register(line)
            except ValueError:
                raise HandshakeFailed(f"the reply to R{r} ({what}) is not a number: {line[:16]!r}") from None
            then(value)
            if problem := judged():
                raise HandshakeFailed(problem)

        def silent() -> str:
            ident.notes.append(f"no reply to R{r} ({what}): {'that' if r != ssc32.R_ENABLE else 'its'} start-up pulse "
                               "offset is not known (SSC-32U V2 firmware answers it: an older one may not)")
            return judged()
        return Step(f"R{r} ({what})", ssc32.encode_read_register(r), reply=lambda: _LineReply(ssc32.CR, parsed),
                    on_silence=silent)

    def set_offset(ch: int) -> Callable[[int], None]:
        def then(value: int) -> None:
            ident.offsets_us[ch] = value
        return then

    def set_enable(value: int) -> None:
        ident.enable = value
        if value & ssc32.ENABLE_NONE:
            return
        does = [w for bit, w in ((ssc32.ENABLE_STRING, "runs its start-up string (bit 0)"),
                                 (ssc32.ENABLE_PULSES, "outputs its stored initial pulse widths (bit 3)")) if value & bit]
        if does:
            ident.notes.append(f"the SSC-32U {' and '.join(does)} at power-on (R0 = {value}): after a reset (a "
                               "brown-out under the servos' load) the servos go there until gspd's next string")
        if value & ssc32.ENABLE_OFFSETS:
            steps.extend(register(ssc32.R_OFFSET0 + ch, f"{channels[ch]}'s start-up pulse offset", set_offset(ch),
                                  last=ch == max(channels)) for ch in sorted(channels))

    def set_version(line: bytes) -> None:
        ident.version = _version_text(line)
        if channels and REGISTER_FIRMWARE.search(ident.version):
            steps.append(register(ssc32.R_ENABLE, "the start-up enable register", set_enable))

    steps = [
        Step("flush", b"", settle_s=flush_s),
        Step("VER (is the SSC-32's logic powered?)", ssc32.encode_cancel() + ssc32.encode_version(),
             reply=lambda: _LineReply(ssc32.CR, set_version)),
    ]
    return Session(steps), ident


def ssc32_probe() -> tuple[Session, ServoIdentity]:
    """Is an SSC-32 on this port? The start-up's own `VER`."""
    return ssc32_startup()
