"""The AHRS and SSC-32 links: open with backoff, hand-shake without blocking, then non-blocking I/O.

The hand-shakes are the sans-I/O sessions of `firmware_protocol.sessions`, driven here one `poll`
a tick (the loop never waits on a device: systemd's watchdog is pinged from that loop) and by the
lockstep rig in simulated time (`gspd.closedloop`). A port that cannot be opened is named with the
OS's reason once, and each retry's outcome is then reported at a calm rate; so is a hand-shake that
fails the same way again. A port that answers nothing its device would is asked whether the other
device is on it (two USB serial adapters swap their names when plugged in the other order), and the
journal says so, naming both keys.
"""

from __future__ import annotations

import re
from typing import Callable

from firmware_protocol import ssc32, yei3space as yei
from firmware_protocol.sessions import (AhrsIdentity, ServoIdentity, Session, ahrs_probe, ahrs_startup, identity_problems,
                                        ssc32_probe, ssc32_startup)

from ..config import AXES, SERVO_BAUDS
from .mount import ALIGNED, MountedDecoder, platform_decoder, tilt_problem
from .ports import Port, PortLost

SLOTS = (0x01, 0x26)  # tared Euler (pitch, yaw, roll), corrected gyro (x, y, z)
HEADER = yei.HEADER_GSPD
RETRY_REPORT_S = 5.0  # at most one "still failing" line per device this often


class SessionRunner:
    """Drives a `Session` with a clock, a writer and a reader; `poll(now)` never blocks."""

    def __init__(self, session: Session, write: Callable[[bytes], object], read: Callable[[], bytes]):
        self.session, self.write, self.read = session, write, read
        self._phase = "begin"
        self._until = 0.0

    def poll(self, now: float) -> str:
        """Advance as far as the bytes and the clock allow; returns the session's state."""
        s = self.session
        while s.state == "busy":
            if self._phase == "begin":
                step = s.step
                if step.send and self.write(step.send) != len(step.send):
                    s.fail(f"{step.what}: the write did not go out whole")
                    break
                self._until, self._phase = now + step.settle_s, "settle"
            if self._phase == "settle":
                if s.step.settle_s > 0:
                    self.read()  # what arrives while settling is a previous session's: discard
                if now < self._until:
                    return s.state
                index = s.index
                s.settled()
                self._until = now + s.step.timeout_s
                self._phase = "reply" if s.index == index else "begin"
                continue
            index = s.index
            s.receive(self.read())
            if s.index != index:
                self._phase = "begin"
            elif s.state == "busy":
                if now >= self._until:
                    s.expire()
                    break
                return s.state
        return s.state


WRONG_DEVICE = ("no reply to", "is not an SSC-32's")  # a hand-shake failure another device on the port explains


_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?")


class CalmReport:
    """What the journal hears of a failure that repeats: a new reason at once, the same one again at
    most every RETRY_REPORT_S, as the count of attempts since the last line."""

    def __init__(self, log: Callable[[str], None]):
        self.log = log
        self.reason = ""  # the reason last said ("" when there is none to repeat)
        self.since = 0  # attempts that failed for it since the last line
        self._next = 0.0

    def failed(self, now: float, reason: str, first: str, again: Callable[[int], str]) -> None:
        """`reason` is compared without its numbers: a sensor's noise in a figure is the same reason.
        A caller whose reason has a symptom that varies and a cause that does not passes the cause."""
        reason = _NUMBER.sub("#", reason)
        if reason != self.reason:
            self.log(first)
            self.reason, self.since, self._next = reason, 0, now + RETRY_REPORT_S
            return
        self.since += 1
        if now >= self._next:
            self.log(again(self.since))
            self.since, self._next = 0, now + RETRY_REPORT_S

    def clear(self) -> None:
        self.reason, self.since = "", 0


class Link:
    """One device: port lifecycle, hand-shake, and what the journal should hear about it.
    `sibling`: the other device's config key and path, for the journal line of a swapped pair."""

    name = "device"
    other = "device"  # what the probe looks for
    other_rates = ""  # what `_asked` adds of the rates the probes tried

    def __init__(self, port: Port, log: Callable[[str], None], sibling: tuple[str, str] | None = None):
        self.port = port
        self.log = log
        self.sibling = sibling
        self.ready = False
        self.handshake_failures = 0
        self.last_failure = ""  # why the last hand-shake failed (the journal's words; "" once ready)
        self._runner: SessionRunner | None = None
        self._probing = ""  # the hand-shake's failure while the probes (`_probes`) run
        self._queue: list = []  # the probes still to run after this one
        self._probe_answer = None
        self._probe_words: Callable[[object], str] | None = None
        self._open_report = CalmReport(log)
        self._handshake_report = CalmReport(log)

    @property
    def problem(self) -> str | None:
        """Why the link is down, in the journal's words (None: up)."""
        if self.ready:
            return None
        if not self.port.is_open and self.port.last_error:
            return f"cannot open {self.port.path}: {self.port.last_error}"
        return f"hand-shake failed: {self.last_failure}" if self.last_failure else "connecting"

    def _new_session(self) -> Session:
        raise NotImplementedError

    def _on_ready(self, session: Session) -> None:
        raise NotImplementedError

    def _probes(self) -> list[tuple[int | None, Callable[[], tuple[Session, object]], Callable[[object], str]]]:
        """What else may be on this port, tried in order after a hand-shake it would explain: (the
        line rate to ask at, None: the config's; the session and the identity it fills; the words
        for what it found)."""
        raise NotImplementedError

    def _start_probe(self) -> bool:
        """Run the next probe on the open port; False when none is left."""
        if not self._queue:
            return False
        baud, make, self._probe_words = self._queue.pop(0)
        session, self._probe_answer = make()
        try:
            if baud is not None:
                self.port.set_line_rate(baud)
        except PortLost:
            return False
        self._runner = SessionRunner(session, self.port.write, self.port.read)
        return True

    def poll(self, now: float) -> bool:
        """Open, hand-shake; True on the poll that makes the link ready."""
        if self.ready:
            return False
        if self._runner is None:
            tries = self.port.failed_opens
            if not self.port.try_open(now):
                if self.port.failed_opens != tries:
                    self._report_open_failure(now)
                return False
            if self._open_report.reason:
                self.log(f"gspd: {self.name}: {self.port.path} opened after {self._open_report.since} failed "
                         f"attempt(s) since the last report")
                self._open_report.clear()
            self._runner = SessionRunner(self._new_session(), self.port.write, self.port.read)
        try:
            state = self._runner.poll(now)
        except PortLost as exc:
            self._fail(now, self._probing or str(exc))
            return False
        if state == "busy":
            return False
        session, self._runner = self._runner.session, None
        if self._probing:
            if state == "done":  # the other device found: that is the reason, whichever symptom led here
                found = self._probe_words(self._probe_answer)  # (a reply to VER or none: the load decides)
                self._fail(now, self._probing + found, same=f"{self.port.path}{found}")
            elif not self._start_probe():
                self._fail(now, self._probing + self._asked())
            return False
        if state == "failed":
            why = f"{self.port.path}: {session.error}"
            if any(w in session.error for w in WRONG_DEVICE):  # the other device on this port, or this one at another rate?
                self._probing, self._queue = why, self._probes()
                if self._start_probe():
                    return False
            self._fail(now, why)
            return False
        self._on_ready(session)
        self.ready = True
        self.last_failure = ""
        self._handshake_report.clear()
        return True

    def _swapped(self, found: str) -> str:
        key = f"{self.name}.port"
        if self.sibling is None:
            return f"; it answers as {found}: {key} names the wrong device's port"
        other_key, other_path = self.sibling
        if other_path == self.port.path:
            return f"; it answers as {found}: {key} and {other_key} name the same port"
        return (f"; it answers as {found}: {key} and {other_key} look swapped ({other_key} = {other_path}): "
                f"set each to its own device's path (a udev rule names them for good: README, Running on the real rig)")

    def _asked(self) -> str:
        return (f" (is this the {self.name}'s port, at {self.name}.baud = {self.port.baud}? it does not answer as "
                f"{self.other} either{self.other_rates})")

    def _fail(self, now: float, why: str, same: str | None = None) -> None:
        """Close the port (the next polls reopen it with backoff) and tell the journal: a new reason at
        once, the same one again at most every RETRY_REPORT_S with how many more attempts it failed.
        `same`: what makes two failures the same reason, when not all of `why` does."""
        self._runner, self._probing = None, ""
        self.handshake_failures += 1
        self.last_failure = why
        self.port.lose(now)
        self._handshake_report.failed(now, why if same is None else same, f"gspd: {self.name} hand-shake failed: {why}",
                                      lambda n: f"gspd: {self.name} hand-shake still fails the same way on {self.port.path}: "
                                                f"{n} more attempt(s) since the last report")

    def _report_open_failure(self, now: float) -> None:
        err = self.port.last_error
        self._open_report.failed(now, err, f"gspd: {self.name}: cannot open {self.port.path}: {err}; retrying with backoff "
                                           f"(next in {self.port.retry_in:.1f} s, at most 5 s apart)",
                                 lambda n: f"gspd: {self.name}: {self.port.path} still cannot be opened ({err}): "
                                           f"{n} more attempt(s) failed")

    def lose(self, now: float) -> None:
        """The port failed in use: close it; the next polls reopen it with backoff."""
        self.ready = False
        self._runner = None
        self.port.lose(now)

    def close(self) -> None:
        if self.port.is_open:
            self.port.lose(0.0)
        self.ready = False


class AhrsLink(Link):
    """The YEI 3-Space; with `tare`, one tilted more than `max_tilt_deg` from level (through the
    mount) is not tared (`gspd.io.mount.tilt_problem`): the hand-shake fails saying so."""

    name = "ahrs"
    other = "an SSC-32"

    def __init__(self, port: Port, interval_us: int, tare: bool, log: Callable[[str], None], mount: dict | None = None,
                 sibling: tuple[str, str] | None = None, max_tilt_deg: float = 90.0, compass: bool = True):
        super().__init__(port, log, sibling)
        self.interval_us, self.tare, self.max_tilt_deg, self.compass = interval_us, tare, max_tilt_deg, compass
        self.mount = mount or ALIGNED  # ahrs.mount
        self.decoder: yei.StreamDecoder | MountedDecoder | None = None
        self.pending: list[yei.Frame] = []
        self.info = AhrsIdentity()
        self._ident = AhrsIdentity()

    def _new_session(self) -> Session:
        level = None if self.max_tilt_deg >= 90.0 else (lambda q: tilt_problem(q, self.mount, self.max_tilt_deg))
        session, self._ident = ahrs_startup(self.interval_us, self.tare, SLOTS, int(HEADER), level=level, compass=self.compass)
        return session

    def _probes(self):
        return [(None, ssc32_probe, lambda ident: self._swapped(f"an SSC-32 does (VER: {ident.version!r})"))]

    def _on_ready(self, session: Session) -> None:
        self.info = self._ident
        self.decoder = platform_decoder(yei.StreamDecoder(SLOTS, HEADER), self.mount, self.tare)
        self.pending = self.decoder.feed(session.leftover)
        for problem in identity_problems(self.info.firmware, self.info.hardware):
            self.log(f"gspd: WARNING: ahrs identity: {problem}")
        overridden = self.info.overridden()
        if overridden:  # said at each start-up: the flash still holds them, and the lab's other software reads them
            self.log(f"gspd: ahrs: its committed settings are not gspd's; set for this session (not committed): "
                     f"{'; '.join(overridden)}")

    def pump(self, readable: bool = False) -> int:
        """Read what has arrived and decode it; frames wait in `pending`. Returns how many arrived."""
        frames = self.decoder.feed(self.port.read(readable))
        self.pending.extend(frames)
        return len(frames)

    def take(self) -> list[yei.Frame]:
        frames, self.pending = self.pending, []
        return frames

    def fileno(self) -> int:
        return self.port.fd

    def stop(self) -> None:
        try:
            self.port.write(yei.encode_command(0x56))
        except PortLost:
            pass


class ServoLink(Link):
    """SSC-32 group moves, written without waiting. A short write leaves a fragment on the line;
    the next string then starts with ESC (discard the partial line, SSC-32U User Guide) and is
    counted as a resync."""

    name = "servo"
    other = "a YEI 3-Space"

    def __init__(self, port: Port, channels: list[int], log: Callable[[str], None], sibling: tuple[str, str] | None = None):
        super().__init__(port, log, sibling)
        self.channels = channels
        self.version = ""
        self.writes = self.dropped = self.partial = self.resyncs = 0
        self._fragment = False
        self._ident = ServoIdentity()

    def _new_session(self) -> Session:
        # the channels in AXES order (rig_links), named as the config names them for the offsets' check
        session, self._ident = ssc32_startup(channels={ch: f"servos.{a}" for ch, a in zip(self.channels, AXES)})
        return session

    other_rates = ", nor as an SSC-32 at another baud"
    RATES = (9600,) + tuple(b for b in reversed(SERVO_BAUDS) if b != 9600)  # the likeliest first: the SSC-32U ships at 9600

    def _probes(self):
        yei_probe = (None, ahrs_probe, lambda ident: self._swapped(f"a YEI 3-Space does (firmware {ident.firmware!r})"))
        return [yei_probe] + [(b, ssc32_probe, lambda ident, b=b: self._rate(b, ident.version)) for b in self.RATES
                              if b != self.port.baud]

    def _rate(self, baud: int, version: str) -> str:
        return (f"; it answers VER at {baud} baud ({version!r}): the SSC-32 is set to {baud} and servo.baud to "
                f"{self.port.baud}: set the board to {self.port.baud} (the SSC-32U's baud button cycles 9600, 38400 and "
                f"115200: both LEDs lit is 115200; the SSC-32's are jumpers)")

    def _on_ready(self, session: Session) -> None:
        self.version = self._ident.version
        self._fragment = False
        for note in self._ident.notes:
            self.log(f"gspd: servo: {self.port.path}: {note}")

    def send(self, pulses) -> bool:
        """One group move; False when the output buffer took none of it (dropped, counted)."""
        wire = ssc32.encode_pulses(dict(zip(self.channels, pulses)))
        if self._fragment:
            wire = ssc32.encode_cancel() + wire
            self.resyncs += 1
        n = self.port.write(wire)
        self.writes += 1
        if n == 0:
            self.dropped += 1
            return False
        self._fragment = n < len(wire)
        if self._fragment:
            self.partial += 1
        return True


def rig_links(cfg, interval_us: int, tare: bool, log: Callable[[str], None]) -> tuple[AhrsLink, ServoLink]:
    """The config's two links (`ahrs.port`, `servo.port`), each told the other's path: a hand-shake
    that fails on a port the other device answers on names the swap."""
    back = cfg["safe"]["reopen_backoff_s"]
    paths = {d: str(cfg.path_of(cfg[d]["port"])) for d in ("ahrs", "servo")}
    ahrs = AhrsLink(Port(paths["ahrs"], cfg["ahrs"]["baud"], back), interval_us, tare, log, cfg["ahrs"]["mount"],
                    sibling=("servo.port", paths["servo"]), max_tilt_deg=cfg["ahrs"]["tare_max_tilt_deg"],
                    compass=cfg["ahrs"]["compass"])
    servo = ServoLink(Port(paths["servo"], cfg["servo"]["baud"], back), [cfg["servos"][a]["channel"] for a in AXES], log,
                      sibling=("ahrs.port", paths["ahrs"]))
    return ahrs, servo
