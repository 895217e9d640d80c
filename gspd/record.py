"""`gspd record`: every gspd/<rig>/** sample to an MCAP file, JSON channels with their JSON Schemas,
and per rig the 3-D frames `gspd foxglove` serves live (`gspd/<rig>/tf`, `foxglove.FrameTransforms`
in protobuf, from `gspd.frames`), so a recording replays in the same Foxglove layout. The frames need
the optional foxglove-sdk; without it the recording says so and holds the JSON channels alone."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

from .frames import foxglove_message
from .mcapfile import FLUSH_S, open_for_recording
from .schemas import BY_KIND
from .service import STOP_SIGNALS
from .telemetry import Subscriber


class RecordError(OSError):
    """Writing the file failed (a full disk, a read-only or lost file system) after `seconds`: the file
    holds what was written before (gspd.mcapfile reads it)."""

    def __init__(self, exc: OSError, seconds: float, counts: dict):
        super().__init__(exc.errno, exc.strerror)
        self.seconds, self.counts = seconds, counts


def record(out: Path, rig: str, connect: str, duration: float | None, log=print) -> dict:
    """Record until `duration` (or SIGINT/SIGTERM/SIGHUP); `rig` may be "*" (every rig: one channel set per
    rig seen). Returns the message counts by kind. A chunk is written every FLUSH_S, so a recorder that is
    killed loses at most that; a write that fails raises RecordError."""
    from mcap.writer import Writer

    counts = dict.fromkeys(BY_KIND, 0)
    stop = {"flag": False}
    fh = open_for_recording(out)  # fails (Busy, or the OS's error) before any zenoh session or signal handler exists
    t0 = time.monotonic()
    # log times: the wall clock when the recording starts, then the monotonic clock's steps, so a
    # clock that NTP steps back mid-recording cannot reorder the file's messages (readers sort by it)
    wall0, mono0 = time.time_ns(), time.monotonic_ns()
    failed: OSError | None = None
    try:
        w = Writer(fh)
        w.start(profile="", library="gspd")
        schemas = {kind: w.register_schema(name=f"gspd.{kind}", encoding="jsonschema", data=json.dumps(schema).encode())
                   for kind, schema in BY_KIND.items()}
        channels: dict[str, int] = {}
        tf_schema = _frames_schema(w, log)
        counts["tf"] = 0
        sub = Subscriber(rig, connect=connect)
        old = {s: signal.signal(s, lambda *_: stop.update(flag=True)) for s in STOP_SIGNALS}
        try:
            log(f"recording rig {rig!r} from {connect}; rigs alive now: {', '.join(sub.alive_rigs()) or 'none'}")
            t_end = None if not duration else t0 + duration
            t_flush = t0 + FLUSH_S
            while not stop["flag"] and (t_end is None or time.monotonic() < t_end):
                time.sleep(0.05)
                if time.monotonic() >= t_flush:  # the chunk so far to the file: a kill loses at most FLUSH_S
                    w.flush()
                    t_flush += FLUSH_S
                while sub.samples:
                    _, key, payload = sub.samples.popleft()
                    kind = key.rsplit("/", 1)[-1]
                    if kind not in schemas:
                        continue
                    if key not in channels:
                        channels[key] = w.register_channel(topic=key, message_encoding="json", schema_id=schemas[kind])
                    now = wall0 + time.monotonic_ns() - mono0  # the wall clock at the start, then monotonic
                    w.add_message(channels[key], log_time=now, data=payload, publish_time=now, sequence=counts[kind])
                    counts[kind] += 1
                    if kind == "telemetry" and tf_schema is not None:
                        _add_frames(w, channels, tf_schema, key, payload, now, counts)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            sub.close()
        w.finish()
    except BrokenPipeError:  # our own stdout's reader left (`gspd record | head`): not the file's failure
        raise
    except OSError as exc:
        failed = exc
    finally:
        try:
            fh.close()
        except OSError as exc:  # the last buffered bytes: the disk was full for them too
            failed = failed or exc
    if failed is not None:
        raise RecordError(failed, time.monotonic() - t0, counts)
    log(f"wrote {out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return counts


def _frames_schema(w, log):
    try:
        from foxglove.messages import FrameTransforms
    except ImportError:
        log("gspd record: the 3-D frames (gspd/<rig>/tf) are not recorded: pip install 'gspd[foxglove]' for them")
        return None
    sch = FrameTransforms.get_schema()
    return w.register_schema(name=sch.name, encoding=sch.encoding, data=sch.data)


def _add_frames(w, channels: dict, schema_id: int, key: str, payload: bytes, now: int, counts: dict) -> None:
    try:
        data = foxglove_message(json.loads(payload), now).encode()
    except (ValueError, KeyError, TypeError):
        return  # a telemetry record without attitudes has no frames
    topic = key.rsplit("/", 1)[0] + "/tf"
    if topic not in channels:
        channels[topic] = w.register_channel(topic=topic, message_encoding="protobuf", schema_id=schema_id)
    w.add_message(channels[topic], log_time=now, data=data, publish_time=now, sequence=counts["tf"])
    counts["tf"] += 1
