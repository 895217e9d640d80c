"""What zenoh refuses, as events: its access control, its user/password authentication, its mutual TLS.

Zenoh (1.x) drops a query its ACL denies and a link whose credentials fail without telling the
application; it only logs them, through Rust's `tracing`, to the process's standard output, and
zenoh-python offers no hook but `init_log_from_env_or(filter)`. So the daemon, when its commands are
secured, turns on exactly those log lines (`FILTER`: the ACL's denials are TRACE, the usrpwd
failures DEBUG, TLS's failed handshakes WARN, anything else only at ERROR), points file descriptor 1 at a pipe, and reads the
pipe in a thread of its own: a refusal becomes a record for the `refused` event, zenoh's errors
become journal lines, the rest of the targets' chatter is dropped. Python's own stdout keeps the
original descriptor. Only zenoh's errors reach the journal, so the reader seldom writes, and a
refusal is a counter, never a queued record: a flood of them costs a dict lookup each.

The lines' texts are zenoh's (checked against eclipse-zenoh 1.10 by tests/test_commands_hil.py);
`ZenohLog` is the one place that knows them.
"""

from __future__ import annotations

import collections
import os
import re
import sys
import threading
import time

ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
AUTH_TARGET = "zenoh_transport::unicast::establishment::accept"
TLS_TARGET = "zenoh_link_tls::unicast"
FILTER = f"error,{ACL_TARGET}=trace,{AUTH_TARGET}=debug,{TLS_TARGET}=warn"
WINDOW_S = 1.0  # refusals are summed per second into one event per distinct refusal: a flood is a count

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_LINE = re.compile(r"^\S+\s+(?P<level>TRACE|DEBUG|INFO|WARN|ERROR)\s.*? (?P<target>zenoh[a-z_]*(?:::[a-z_0-9]+)*): (?P<msg>.*)$")
_ACL = re.compile(r"^\S+ on (?P<subject>\S+) is unauthorized to (?P<message>.+?) \((?P<flow>\w+)\) on (?P<key>\S+)$")
_CACHING = re.compile(r"^ACL \((?:ingress|egress)\): caching permissions for `(?P<key>[^`]*)`")
_USER = re.compile(r"Username\(([^)]*)\)")
_INTERFACE = re.compile(r"Interface\(([^)]*)\)")
# usrpwd's refusals (zenoh-transport unicast/establishment/ext/auth/usrpwd.rs): its text → our reason
AUTH_REASONS = {
    "Recv InitSyn. Expected extension": "no credentials",
    "Recv OpenSyn. Invalid user": "unknown user",
    "Recv OpenSyn. Invalid password": "wrong password",
}
# mutual TLS's failed handshakes (zenoh-link-tls, rustls's alerts): its words → our reason
TLS_REASONS = {
    "invalid peer certificate": "a certificate the lab's CA did not sign",
    "received fatal alert": "the peer does not trust this daemon's certificate",
}
_HINT = re.compile(r"\.? Hint: .*$")  # zenoh appends a hint about open-file limits to every accept error


def _refusal(by: str, reason: str, user: str | None = None, key: str | None = None, interface: str | None = None) -> dict:
    """The `refused` event's fields (bar `count`, which `Refusals` adds)."""
    return {"by": by, "reason": reason, "user": user, "key": key, "interface": interface}


class ZenohLog:
    """zenoh's log, a line at a time (no pipe, no clock: the tap feeds it, the tests feed it text)."""

    def __init__(self):
        self._caching: str | None = None  # the key whose permissions zenoh is listing, not applying

    def feed(self, line: str) -> dict | str | None:
        """A refusal (the `refused` event's fields), the line itself when it is worth the journal (an
        error, or any target but the two turned on here, or not zenoh's format), or None (chatter)."""
        text = _ANSI.sub("", line).rstrip("\n")
        m = _LINE.match(text)
        if m is None:
            return text or None
        target, msg = m["target"], m["msg"]
        if target == ACL_TARGET:
            c = _CACHING.match(msg)
            if c:  # a peer declared a key: zenoh lists every permission on it, applied to no message
                self._caching = c["key"]
                return None
            a = _ACL.match(msg)
            if a and a["key"] != self._caching:
                self._caching = None
                user, iface = _USER.search(a["subject"]), _INTERFACE.search(a["subject"])
                return _refusal("access control", f"not allowed to {a['message'].lower()} ({a['flow']})",
                                user[1] if user else None, a["key"], iface[1] if iface else None)
        if target == AUTH_TARGET and "UsrPwd extension" in msg:
            for words, reason in AUTH_REASONS.items():
                if words in msg:
                    return _refusal("authentication", reason)
        if target == TLS_TARGET:
            for words, reason in TLS_REASONS.items():
                if msg.startswith(words):
                    detail = _HINT.sub("", msg[len(words):]).strip(" :.")
                    return _refusal("tls", f"{reason} ({detail})" if detail else reason)
            return text  # its other warnings and errors: the journal's
        if m["level"] == "ERROR" or target not in (ACL_TARGET, AUTH_TARGET):
            return text
        return None


class Refusals:
    """Refusals summed per distinct (by, reason, user, key) until the loop takes them."""

    def __init__(self, clock=time.monotonic):
        self._lock = threading.Lock()
        self._counts: collections.Counter = collections.Counter()
        self._fields: dict[tuple, dict] = {}
        self._clock = clock
        self._next = 0.0
        self.total = 0

    def add(self, r: dict) -> None:
        key = (r["by"], r["reason"], r["user"], r["key"])
        with self._lock:
            self._counts[key] += 1
            self._fields.setdefault(key, r)
            self.total += 1

    def take(self) -> list[dict]:
        """At most once a `WINDOW_S`: each distinct refusal seen since, with its `count`."""
        if not self._counts:  # the loop asks every tick: no clock read while nothing was refused
            return []
        now = self._clock()
        if now < self._next:
            return []
        with self._lock:
            out = [dict(self._fields[k], count=n) for k, n in self._counts.items()]
            self._counts.clear()
            self._fields.clear()
        self._next = now + WINDOW_S
        return out


class ZenohLogTap:
    """Fd 1 to a pipe, zenoh's log on it, read here. `start()` once per process, before the session."""

    def __init__(self, refusals: Refusals, log=None):
        self.refusals = refusals
        self.log = log  # a whole line to the journal (gspd.daemon.core.stderr_line)
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        import zenoh

        os.fstat(1)  # OSError when fd 1 is closed: a pipe made now could land on it
        if sys.stdout is not None:
            sys.stdout.flush()
        saved = os.dup(1)
        r, w = os.pipe()
        os.dup2(w, 1)
        os.close(w)
        if sys.stdout is not None:
            sys.stdout = open(saved, "w", buffering=1, closefd=False)  # Python's prints: the old stdout still
        self._thread = threading.Thread(target=self._read, args=(r,), name="gspd-zenoh-log", daemon=True)
        self._thread.start()
        zenoh.init_log_from_env_or(FILTER)  # RUST_LOG, when the service sets it, wins: zenoh's own rule

    def _read(self, fd: int) -> None:
        log = ZenohLog()
        with open(fd, "r", encoding="utf-8", errors="replace") as f:
            for line in f:
                got = log.feed(line)
                if isinstance(got, dict):
                    self.refusals.add(got)
                elif got and self.log is not None:
                    self.log(f"gspd: zenoh: {got}")
