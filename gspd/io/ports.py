"""Serial ports on pyserial, opened by path, non-blocking, with reopen backoff."""

from __future__ import annotations

import errno
import os

import serial


class PortLost(OSError):
    """The device path vanished or the port failed: reopen with backoff."""


class Port:
    """One serial device; `read()` never blocks, errors become PortLost."""

    def __init__(self, path: str, baud: int, backoff_s: float = 0.2, backoff_max_s: float = 5.0):
        self.path, self.baud = path, baud
        self.backoff0, self.backoff_max = backoff_s, backoff_max_s
        self.ser: serial.Serial | None = None
        self._next_try = 0.0
        self._backoff = backoff_s
        self.opens = 0
        self.losses = 0
        self.fd = -1
        self.last_error = ""  # why the last open failed: the OS's words, for the journal
        self.failed_opens = 0

    @property
    def is_open(self) -> bool:
        return self.ser is not None

    def try_open(self, now: float) -> bool:
        """Open if the backoff allows; True when the port is open."""
        if self.ser is not None:
            return True
        if now < self._next_try:
            return False
        try:
            self.ser = serial.Serial(self.path, self.baud, timeout=0, write_timeout=0.05, exclusive=True)
            self.fd = self.ser.fileno()
            os.set_blocking(self.fd, False)  # the loop reads and writes the fd itself: pyserial's own
            self.opens += 1                   # write path (select + timeout bookkeeping) cost ~100 µs a call
            self._backoff = self.backoff0
            self.last_error = ""
            return True
        except (OSError, serial.SerialException, ValueError) as exc:
            self.last_error = _os_words(exc, self.path)
            self.failed_opens += 1
            self._next_try = now + self._backoff
            self._backoff = min(self._backoff * 2, self.backoff_max)
            return False

    def set_line_rate(self, baud: int) -> None:
        """Talk at `baud` until the port is next opened (which takes `self.baud` again): a probe for
        a device set to another rate than the config's."""
        try:
            self.ser.baudrate = baud
        except (OSError, ValueError, serial.SerialException) as exc:
            raise PortLost(f"{self.path}: cannot set {baud} baud: {exc}") from None

    def lose(self, now: float) -> None:
        if self.ser is not None:
            try:
                self.ser.close()
            except (OSError, serial.SerialException):
                pass
        self.ser = None
        self.losses += 1
        self._next_try = now + self._backoff

    def read(self, readable: bool = False) -> bytes:
        """Whatever has arrived (b"" when nothing); a vanished device raises PortLost. `readable`:
        select() said so — then no data means the device is gone (pyserial's own rule)."""
        if self.ser is None:
            raise PortLost(f"{self.path}: not open")
        try:
            data = os.read(self.fd, 65536)  # raw tty, VMIN = VTIME = 0: b"" when nothing is there
        except BlockingIOError:
            return b""
        except OSError as exc:
            raise PortLost(f"{self.path}: {exc}") from None
        if readable and not data:
            raise PortLost(f"{self.path}: readable but no data (device disconnected?)")
        return data

    @property
    def retry_in(self) -> float:
        """The current backoff: how long until the next open attempt after a failure."""
        return self._backoff

    def write(self, data: bytes) -> int:
        """Write what the output buffer takes now and return how many bytes that was: never waits
        (a full buffer is the line's backlog; the caller decides what a short write means)."""
        if self.ser is None:
            raise PortLost(f"{self.path}: not open")
        try:
            return os.write(self.fd, data)
        except BlockingIOError:
            return 0
        except OSError as exc:
            raise PortLost(f"{self.path}: {exc}") from None



# What each refusal to open a serial port means on a lab PC, and what to do about it.
OPEN_HINTS = {
    errno.ENOENT: "not there: unplugged, or the udev rule that names it is not installed (README: Running on the real rig)",
    errno.EACCES: "the daemon's user may not open it: add it to the dialout group (README: useradd --groups dialout)",
    errno.EAGAIN: "another program holds it (ModemManager, a serial terminal, a second daemon): `fuser -v PATH` names it",
    errno.EBUSY: "another program holds it (ModemManager, a serial terminal, a second daemon): `fuser -v PATH` names it",
    errno.ENXIO: "no device behind it (the adapter is there but its device went away)",
    errno.ENOTTY: "not a serial device (a file, or a device of another kind): check the config's port",
    errno.EISDIR: "a folder, not a serial device: check the config's port",
}


def _os_words(exc: Exception, path: str = "PATH") -> str:
    """`[Errno 2] No such file or directory: ...what it means`, without pyserial's repetition of the path."""
    code = getattr(exc, "errno", None)
    if not code and "Inappropriate ioctl for device" in str(exc):  # pyserial's "Could not configure port: (25, ...)"
        code = errno.ENOTTY
    if code:
        hint = OPEN_HINTS.get(code)
        return f"[Errno {code}] {os.strerror(code)}" + (f": {hint.replace('PATH', path)}" if hint else "")
    return str(exc)
