"""`gspd record`: every gspd/<rig>/** sample to an MCAP file, JSON channels with their JSON Schemas."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

from .schemas import BY_KIND
from .telemetry import Subscriber


def record(out: Path, rig: str, connect: str, duration: float | None, log=print) -> dict:
    from mcap.writer import Writer

    sub = Subscriber(rig, connect=connect)
    stop = {"flag": False}
    old = {s: signal.signal(s, lambda *_: stop.update(flag=True)) for s in (signal.SIGINT, signal.SIGTERM)}
    counts: dict[str, int] = {}
    with open(out, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="gspd")
        channels = {}
        for kind, schema in BY_KIND.items():
            sid = w.register_schema(name=f"gspd.{kind}", encoding="jsonschema", data=json.dumps(schema).encode())
            channels[kind] = w.register_channel(topic=f"gspd/{rig}/{kind}", message_encoding="json", schema_id=sid)
            counts[kind] = 0
        t_end = None if not duration else time.monotonic() + duration
        try:
            while not stop["flag"] and (t_end is None or time.monotonic() < t_end):
                time.sleep(0.05)
                while sub.samples:
                    _, key, payload = sub.samples.popleft()
                    kind = key.rsplit("/", 1)[-1]
                    if kind in channels:
                        now = time.time_ns()
                        w.add_message(channels[kind], log_time=now, data=payload, publish_time=now, sequence=counts[kind])
                        counts[kind] += 1
        finally:
            w.finish()
            sub.close()
            for s, h in old.items():
                signal.signal(s, h)
    log(f"wrote {out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return counts
