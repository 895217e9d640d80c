"""`gspd foxglove`: the rig's zenoh keys served to Foxglove over its WebSocket protocol.

A process of its own, never inside the daemon's loop: it subscribes to gspd/<rig>/** as `gspd
monitor` does and serves, through the official foxglove-sdk (optional extra `foxglove`), every
telemetry, status and event key as a JSON channel with its JSON Schema (`gspd.schemas`), and per
rig a `foxglove.FrameTransforms` channel `gspd/<rig>/tf` (`gspd.frames`: world → rig → base →
platform, and the target as a ghost frame). Zenoh's callback only queues the sample; the main
thread logs it, so a slow WebSocket client never reaches the subscriber. The zenoh session outlives
the daemon: when the daemon stops and starts again, its keys come back on the same channels.
"""

from __future__ import annotations

import collections
import json
import signal
import threading
import time

from .frames import foxglove_message
from .schemas import BY_KIND
from .service import STOP_SIGNALS

MISSING = "gspd foxglove needs the foxglove-sdk: pip install 'gspd[foxglove]'"


class Bridge:
    """Zenoh → Foxglove WebSocket server; `pump()` forwards what arrived."""

    def __init__(self, rig: str, connect: str = "", listen: str = "", host: str = "127.0.0.1", port: int = 8765):
        try:
            import foxglove
            from foxglove.channels import FrameTransformsChannel
        except ImportError:
            raise RuntimeError(MISSING) from None
        import zenoh

        from .telemetry import client_auth, client_tls, zenoh_config

        self._fg, self._tf_channel = foxglove, FrameTransformsChannel
        self.server = foxglove.start_server(name=f"gspd {rig}", host=host, port=port)
        self.port = self.server.port
        self._schemas = {kind: foxglove.Schema(name=f"gspd.{kind}", encoding="jsonschema", data=json.dumps(s).encode())
                         for kind, s in BY_KIND.items()}
        self.channels: dict[str, object] = {}
        self.frames: dict[str, object] = {}
        self.counts = collections.Counter()
        self._queue: collections.deque = collections.deque(maxlen=100_000)
        self._wake = threading.Event()
        conf = zenoh_config({"mode": "peer", "listen": listen, "connect": connect, "multicast_scouting": False}, client_auth(), client_tls())
        self.session = zenoh.open(conf)
        self._sub = self.session.declare_subscriber(f"gspd/{rig}/**", self._on)

    def _on(self, sample) -> None:  # zenoh thread: copy and return
        self._queue.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))
        self._wake.set()

    def pump(self, timeout: float = 0.05) -> int:
        """Forward every queued sample; wait up to `timeout` for one. Returns how many went out."""
        if not self._queue:
            self._wake.wait(timeout)
            self._wake.clear()
        n = 0
        while self._queue:
            t_ns, key, payload = self._queue.popleft()
            kind = key.rsplit("/", 1)[-1]
            if kind not in self._schemas:
                continue
            ch = self.channels.get(key)
            if ch is None:
                ch = self.channels[key] = self._fg.Channel(key, schema=self._schemas[kind], message_encoding="json")
            ch.log(payload, log_time=t_ns)
            self.counts[kind] += 1
            n += 1
            if kind == "telemetry":
                self._log_frames(key, payload, t_ns)
        return n

    def _log_frames(self, key: str, payload: bytes, t_ns: int) -> None:
        try:
            tel = json.loads(payload)
            msg = foxglove_message(tel, t_ns)
        except (ValueError, KeyError, TypeError):
            self.counts["bad_telemetry"] += 1
            return
        topic = key.rsplit("/", 1)[0] + "/tf"
        ch = self.frames.get(topic)
        if ch is None:
            ch = self.frames[topic] = self._tf_channel(topic)
        ch.log(msg, log_time=t_ns)
        self.counts["tf"] += 1

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()
        self.server.stop()


def serve(rig: str, connect: str, listen: str, host: str, port: int, duration: float | None, log=print) -> dict:
    """Run the bridge until `duration` or SIGINT/SIGTERM/SIGHUP; the counts forwarded by kind."""
    bridge = Bridge(rig, connect=connect, listen=listen, host=host, port=port)
    stop = {"flag": False}
    old = {s: signal.signal(s, lambda *_: stop.update(flag=True)) for s in STOP_SIGNALS}
    try:
        log(f"gspd foxglove: rig {rig!r} from {connect or listen}; Foxglove WebSocket on ws://{host}:{bridge.port} "
            f"(open it in Foxglove: {bridge.server.app_url()})")
        t_end = None if not duration else time.monotonic() + duration
        while not stop["flag"] and (t_end is None or time.monotonic() < t_end):
            bridge.pump()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        bridge.close()
    return dict(bridge.counts)
