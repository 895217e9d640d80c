"""The AHRS and SSC-32 drivers: hand-shakes as the vendor tools do them, then non-blocking I/O.

AHRS start-up (protocols.md §1.11, the official API's order): stop a leftover stream (`F7 56 56`),
wait and flush, read the firmware version and serial number, set the response header to 0x4F
(success, timestamp, echo, checksum, length), the slots (tared Euler, corrected gyro), the interval
(the loop period), optionally tare, and start the stream with 0xF9, parsing its headed reply.
SSC-32: `VER` must answer (an unpowered MCU does not: §2.15).
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_protocol import ssc32, yei3space as yei

from .ports import Port, PortLost

SLOTS = (0x01, 0x26)  # tared Euler (pitch, yaw, roll), corrected gyro (x, y, z)
HEADER = yei.HEADER_GSPD


class HandshakeError(PortLost):
    """The device did not answer the start-up as it should."""


@dataclass
class AhrsInfo:
    firmware: str = ""
    serial: int = 0


class Ahrs:
    def __init__(self, port: Port, interval_us: int, tare: bool):
        self.port = port
        self.interval_us = interval_us
        self.tare = tare
        self.decoder: yei.StreamDecoder | None = None
        self.pending: list[yei.Frame] = []
        self.info = AhrsInfo()

    def _ask(self, cmd: int, *args, timeout: float = 0.5):
        self.port.write(yei.encode_command(cmd, *args))
        dec = yei.ReplyDecoder(cmd, 0)
        data = self.port.read_exact(dec.size, timeout)
        dec.receive_data(data)
        ev = dec.next_event()
        if ev is yei.NEED_DATA:
            raise HandshakeError(f"{self.port.path}: no reply to command 0x{cmd:02X} within {timeout} s")
        return ev.values

    def handshake(self) -> None:
        p = self.port
        p.write(yei.encode_command(0x56))  # a previous session may have left it streaming
        p.flush_input(0.1)
        fw = self._ask(0xDF)[0]
        self.info = AhrsInfo(fw.decode("ascii", "replace").strip("\x00 "), int(self._ask(0xED)[0]))
        p.write(yei.encode_command(0xDD, int(HEADER)))
        p.write(yei.encode_command(0x50, *yei.pad_slots(SLOTS)))
        p.write(yei.encode_command(0x52, self.interval_us, 0xFFFFFFFF, 0))
        if self.tare:
            p.write(yei.encode_command(0x60))
        if self._ask(0xDE)[0] != int(HEADER):
            raise HandshakeError(f"{p.path}: the response header did not take (committed settings?)")
        p.write(yei.encode_command(0x55, header=True))
        start = yei.ReplyDecoder(0x55, HEADER)
        start.receive_data(p.read_exact(yei.header_size(HEADER), 0.5))
        try:
            ev = start.next_event()
        except yei.RemoteProtocolError as exc:
            raise HandshakeError(f"{p.path}: stream start: {exc}") from None
        if ev is yei.NEED_DATA:
            raise HandshakeError(f"{p.path}: no reply to the stream start")
        self.decoder = yei.StreamDecoder(SLOTS, HEADER)
        self.pending = []

    def pump(self, readable: bool = False) -> int:
        """Read what has arrived and decode it; frames wait in `pending`. Returns how many arrived."""
        frames = self.decoder.feed(self.port.read(readable))
        self.pending.extend(frames)
        return len(frames)

    def take(self) -> list[yei.Frame]:
        frames, self.pending = self.pending, []
        return frames

    def fileno(self) -> int:
        return self.port.ser.fileno()

    def stop(self) -> None:
        try:
            self.port.write(yei.encode_command(0x56))
        except PortLost:
            pass


class Servo:
    def __init__(self, port: Port, channels: list[int]):
        self.port = port
        self.channels = channels
        self.version = ""
        self.writes = 0

    def handshake(self) -> None:
        self.port.flush_input(0.02)
        self.port.write(ssc32.encode_version())
        reply = self.port.read_until(b"\r", 0.5)
        if not reply.endswith(b"\r"):
            raise HandshakeError(f"{self.port.path}: no VER reply (is the SSC-32's logic powered?)")
        self.version = ssc32.decode_version(reply)

    def send(self, pulses) -> int:
        wire = ssc32.encode_pulses(dict(zip(self.channels, pulses)))
        self.port.write(wire)
        self.writes += 1
        return len(wire)
