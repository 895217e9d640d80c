"""The virtual rig in real time behind pseudo-terminals, on stable paths `<run dir>/ahrs` and `<run dir>/servo`.

The lockstep rig is advanced to the wall clock about once a millisecond; bytes the host writes to a
pty are handed to the rig at the time they are read, and bytes the rig delivers are written to the
pty when their last bit has arrived, so the host sees the line rate. An unplug fault closes the pty
and removes its symlink; the replug makes a new pty behind the same path, as udev would.
"""

from __future__ import annotations

import errno
import fcntl
import os
import select
import signal
import termios
import time
import tty
from pathlib import Path
from typing import Callable

from gspd.service import STOP_SIGNALS

from .lockstep import DEVICES, Lockstep

LAG_S = 0.005  # a gap a quarter of the SSC-32's 20 ms frame: a command that late can miss its frame
LAG_EVERY_S = 10.0  # `gspd sim` says it lagged at most this often (a loaded host would fill a journal)


_SPEEDS = {getattr(termios, f"B{b}"): b for b in (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)
           if hasattr(termios, f"B{b}")}


def misread(data: bytes) -> bytes:
    """What a UART at another rate makes of `data`: framing garbage, never a CR or an ESC (modelled:
    the bit pattern at a wrong rate is no byte that was sent, so no line ends and none is cancelled)."""
    return bytes(((b ^ 0x5A) | 0x80) for b in data)


class PtyPort:
    """One pty pair; the symlink points at the slave, the rig holds the master. `uart_baud`: the
    device's own line rate behind a USB serial adapter (the SSC-32's FTDI): a host that opens the
    port at another rate reads and writes framing garbage (None: a CDC-ACM device, the YEI over
    USB, which has no line rate)."""

    def __init__(self, path: Path, uart_baud: int | None = None):
        self.path = path
        self.uart_baud = uart_baud
        self.master: int | None = None
        self.slave: int | None = None
        self.pending = bytearray()  # rig output the pty could not take yet

    def mismatched(self) -> bool:
        """The host set the port to another rate than the device's (the pty shares its termios)."""
        if self.uart_baud is None or self.master is None:
            return False
        return _SPEEDS.get(termios.tcgetattr(self.master)[4]) != self.uart_baud

    def open(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no line discipline: CR stays CR, bytes pass untouched
        os.set_blocking(master, False)
        self.master, self.slave = master, slave
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.path)  # atomic: a client never sees a half-made path

    def close(self) -> None:
        self.path.unlink(missing_ok=True)
        for fd in (self.master, self.slave):
            if fd is not None:
                os.close(fd)
        self.master = self.slave = None
        self.pending.clear()

    @property
    def is_open(self) -> bool:
        return self.master is not None

    def read(self) -> bytes:
        try:
            return os.read(self.master, 65536)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:
                return b""
            raise

    def unread(self) -> int:
        """Bytes waiting for the host: ours not yet written, plus the pty's own buffer."""
        if self.slave is None:
            return 0
        buf = fcntl.ioctl(self.slave, termios.FIONREAD, b"\0\0\0\0")
        return len(self.pending) + int.from_bytes(buf, "little")

    def flush(self) -> None:
        while self.pending:
            try:
                n = os.write(self.master, self.pending)
            except BlockingIOError:
                return
            del self.pending[:n]


class RigServer:
    """Serve a Lockstep rig in real time on ptys."""

    def __init__(self, rig: Lockstep, run_dir: Path):
        self.rig = rig
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.ports = {name: PtyPort(self.run_dir / name, rig.scenario["servo"]["baud"] if name == "servo" else None)
                      for name in DEVICES}
        self._stop = False
        self.lag_s = 0.0  # the longest gap between two passes since the caller last set it to 0 (s)
        # The pty's own buffer is part of the host's unread backlog (the firmware's overflow rule).
        for name, port in self.ports.items():
            link = rig.links[name]
            link.extra_backlog = port.unread

    def paths(self) -> dict[str, Path]:
        return {name: port.path for name, port in self.ports.items()}

    def stop(self, *_: object) -> None:
        self._stop = True

    def serve(
        self,
        duration: float = 0.0,
        every_second: Callable[[Lockstep], None] | None = None,
        ready: Callable[[], None] | None = None,
        period: float = 0.001,
    ) -> None:
        """Run until `duration` s of rig time (0 = until stop()/SIGINT/SIGTERM/SIGHUP)."""
        for port in self.ports.values():
            port.open()
        if ready is not None:
            ready()
        old = {s: signal.signal(s, self.stop) for s in STOP_SIGNALS}
        t0 = time.monotonic()
        next_print = 1.0
        before = 0.0
        try:
            while not self._stop:
                now = time.monotonic() - t0
                # a pass later than LAG_S after the one before: the host's bytes of that gap reach
                # the devices that late (a loaded host), where a real device takes them as they come
                self.lag_s = max(self.lag_s, now - before)
                before = now
                if duration and now >= duration:
                    break
                # The rig first runs to now, then takes what the host wrote meanwhile, at now: a byte
                # the sim reads late (a stalled process) reaches the devices late, never before the
                # host sent it.
                self.rig.run_until(now)
                self._sync_plugs()
                for name, port in self.ports.items():
                    if port.is_open:
                        data = port.read()
                        if data and self.rig.connected(name):
                            self.rig.write(name, misread(data) if port.mismatched() else data)
                for name, port in self.ports.items():
                    if port.is_open and self.rig.connected(name):
                        out = self.rig.read(name)
                        port.pending += misread(out) if out and port.mismatched() else out
                        port.flush()
                if every_second is not None and self.rig.t >= next_print:
                    every_second(self.rig)
                    next_print += 1.0
                self._wait(period)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            for port in self.ports.values():
                port.close()

    def _wait(self, period: float) -> None:
        """Sleep up to `period`, waking early when a host writes."""
        fds = [p.master for p in self.ports.values() if p.is_open]
        select.select(fds, [], [], period)

    def _sync_plugs(self) -> None:
        for name, port in self.ports.items():
            up = self.rig.connected(name)
            if up and not port.is_open:
                port.open()
            elif not up and port.is_open:
                port.close()
