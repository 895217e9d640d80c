"""Telemetry over Eclipse Zenoh: a bounded drop-oldest queue filled by the control loop, emptied by a
publisher thread of its own, so publishing never blocks or slows the loop.

Keys under `gspd/<rig>/`: `telemetry` (every `decimation`-th tick), `status` (1 Hz), `event`
(transitions and faults), and the liveliness token `alive`. Payloads are JSON, schema version
`SCHEMA_VERSION` (docs/telemetry.md). The loop hands over plain tuples; JSON encoding happens on
the publisher thread.
"""

from __future__ import annotations

import collections
import json
import threading
import time
from typing import Any

SCHEMA_VERSION = 1


def zenoh_config(tel: dict):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(tel["mode"]))
    listen = [e.strip() for e in tel["listen"].split(",") if e.strip()]
    connect = [e.strip() for e in tel["connect"].split(",") if e.strip()]
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(tel["multicast_scouting"])))
    return conf


class Telemetry:
    """Publisher side. `submit(kind, payload)` is what the loop calls: O(1), never blocks."""

    def __init__(self, rig: str, tel: dict):
        self.prefix = f"gspd/{rig}"
        self.tel = tel
        self.enabled = tel["mode"] != "off"
        self.queue: collections.deque = collections.deque(maxlen=tel["queue"])
        self.dropped = 0
        self.published = 0
        self.errors = 0
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._session = None
        self._pubs: dict[str, Any] = {}
        self._token = None

    def open(self) -> None:
        if not self.enabled:
            return
        import zenoh

        self._session = zenoh.open(zenoh_config(self.tel))
        for kind in ("telemetry", "status", "event"):
            self._pubs[kind] = self._session.declare_publisher(f"{self.prefix}/{kind}")
        self._token = self._session.liveliness().declare_token(f"{self.prefix}/alive")
        self._thread = threading.Thread(target=self._run, name="gspd-telemetry", daemon=True)
        self._thread.start()

    def submit(self, kind: str, payload: dict) -> None:
        if not self.enabled:
            return
        if len(self.queue) == self.queue.maxlen:
            self.dropped += 1  # deque(maxlen) drops the oldest on append
        self.queue.append((kind, payload))

    def kick(self) -> None:
        """Let the publisher thread run now: the loop calls this after a tick, when it is about to
        sleep, so JSON encoding takes the GIL in the loop's idle time and not in the middle of a tick."""
        if self.queue:
            self._wake.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.1)
            self._wake.clear()
            while self.queue:
                try:
                    kind, payload = self.queue.popleft()
                except IndexError:
                    break
                try:
                    self._pubs[kind].put(json.dumps(payload, separators=(",", ":")))
                    self.published += 1
                except Exception:  # noqa: BLE001 - a telemetry failure must never reach the loop
                    self.errors += 1

    def close(self, timeout: float = 1.0) -> None:
        """Flush what is queued (bounded by `timeout`), then undeclare and close: an unclosed zenoh
        session can hang interpreter exit (zenoh-python docs)."""
        if not self.enabled or self._session is None:
            return
        end = time.monotonic() + timeout
        while self.queue and time.monotonic() < end:
            self._wake.set()
            time.sleep(0.01)
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
        for p in self._pubs.values():
            p.undeclare()
        if self._token is not None:
            self._token.undeclare()
        self._session.close()
        self._session = None


class Subscriber:
    """For tools and tests: collect every gspd/<rig>/** sample as (key, dict)."""

    def __init__(self, rig: str, connect: str = "", keys: str = "**", listen: str = ""):
        import zenoh

        conf = zenoh_config({"mode": "peer", "listen": listen, "connect": connect, "multicast_scouting": False})
        self.session = zenoh.open(conf)
        self.samples: collections.deque = collections.deque(maxlen=1_000_000)
        self._sub = self.session.declare_subscriber(f"gspd/{rig}/{keys}", self._on)

    def _on(self, sample) -> None:  # zenoh thread: copy and return, never block
        self.samples.append((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))

    def decoded(self, suffix: str) -> list[dict]:
        return [json.loads(p) for _, k, p in list(self.samples) if k.endswith("/" + suffix)]

    def alive(self, rig: str) -> bool:
        return any(True for _ in self.session.liveliness().get(f"gspd/{rig}/alive"))

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()
