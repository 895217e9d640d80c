"""`gspd foxglove`: the zenoh keys on Foxglove's WebSocket protocol, seen by a client speaking it."""

import json
import math
import socket
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import given, strategies as st
from scipy.spatial.transform import Rotation

from gspd.frames import transforms


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@given(st.lists(st.floats(-1.2, 1.2), min_size=9, max_size=9))
def test_frames_compose_to_the_measured_attitude(v):
    """rig → base → platform is the platform's attitude; rig → target the reference's."""
    tel = {"base": v[0:3], "attitude": v[3:6], "reference": v[6:9]}
    tf = {(p, c): Rotation.from_quat(q) for p, c, q in transforms(tel)}
    att = lambda a: Rotation.from_euler("YXZ", [a[1], a[0], a[2]])  # noqa: E731 - [pitch, yaw, roll]
    assert np.allclose((tf["rig", "base"] * tf["base", "platform"]).as_matrix(), att(v[3:6]).as_matrix(), atol=1e-9)
    assert np.allclose(tf["rig", "target"].as_matrix(), att(v[6:9]).as_matrix(), atol=1e-9)
    assert np.allclose(tf["world", "rig"].apply([0, 1, 0]), [0, 0, 1], atol=1e-12)  # the AHRS's up is Foxglove's z


class Client:
    """A minimal Foxglove WebSocket protocol client (the SDK's own `foxglove.sdk.v1` subprotocol)."""

    def __init__(self, port: int):
        from websockets.sync.client import connect

        self._cm = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"])
        self.ws = self._cm.__enter__()
        self.channels: dict[int, dict] = {}
        self.messages: list[tuple[int, int, bytes]] = []  # (subscription, timestamp ns, payload)
        self.received: list[tuple[int, bytes]] = []  # (wall-clock receive ns, payload): for bench/bench_foxglove.py

    def poll(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                m = self.ws.recv(timeout=0.05)
            except TimeoutError:
                continue
            if isinstance(m, bytes):
                if m[0] == 0x01:
                    sub, ts = struct.unpack_from("<IQ", m, 1)
                    self.messages.append((sub, ts, m[13:]))
                    self.received.append((time.time_ns(), m[13:]))
            else:
                op = json.loads(m)
                if op.get("op") == "advertise":
                    for ch in op["channels"]:
                        self.channels[ch["id"]] = ch

    def channel(self, topic: str) -> dict:
        return next(c for c in self.channels.values() if c["topic"] == topic)

    def subscribe(self, sub_id: int, channel_id: int) -> None:
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sub_id, "channelId": channel_id}]}))

    def close(self) -> None:
        self._cm.__exit__(None, None, None)


TEL = {"v": 1, "t": 1.0, "seq": 1, "mode": "RUNNING", "attitude": [0.1, 0.2, -0.05], "rate": [0, 0, 0],
       "reference": [0.0, 0.2, 0.0], "error": [0.1, 0.0, -0.05], "base": [0.05, 0.0, 0.02], "command": [0, 0, 0],
       "pulse_us": [1500, 1500, 1500]}


def test_the_bridge_serves_the_keys_with_schemas_and_frames_and_outlives_the_daemon():
    pytest.importorskip("foxglove")
    pytest.importorskip("websockets")
    import zenoh

    from gspd.foxglove_bridge import Bridge
    from gspd.telemetry import zenoh_config

    zport = free_port()
    bridge = Bridge("fx", listen=f"tcp/127.0.0.1:{zport}", port=0)
    stop = threading.Event()
    pump = threading.Thread(target=lambda: [bridge.pump() for _ in iter(stop.is_set, True)], daemon=True)
    pump.start()

    def daemon_session():
        conf = zenoh_config({"mode": "peer", "listen": "", "connect": f"tcp/127.0.0.1:{zport}", "multicast_scouting": False})
        s = zenoh.open(conf)
        time.sleep(0.5)  # the link is up
        return s

    try:
        d = daemon_session()
        for k in range(3):
            d.put("gspd/fx/telemetry", json.dumps({**TEL, "seq": k}))
        d.put("gspd/fx/status", json.dumps({"v": 1, "mode": "RUNNING"}))
        client = Client(bridge.port)
        client.poll(1.0)
        tel_ch = client.channel("gspd/fx/telemetry")
        tf_ch = client.channel("gspd/fx/tf")
        assert tel_ch["encoding"] == "json" and tel_ch["schemaEncoding"] == "jsonschema"
        assert "pulse_us" in json.loads(tel_ch["schema"])["properties"]
        assert tf_ch["schemaName"] == "foxglove.FrameTransforms" and tf_ch["encoding"] == "protobuf"
        assert client.channel("gspd/fx/status")["schemaName"] == "gspd.status"
        client.subscribe(1, tel_ch["id"])
        client.subscribe(2, tf_ch["id"])
        client.poll(0.3)
        d.put("gspd/fx/telemetry", json.dumps({**TEL, "seq": 10}))
        client.poll(1.0)
        got = [json.loads(p) for s, _, p in client.messages if s == 1]
        assert got and got[-1] == {**TEL, "seq": 10}
        assert any(s == 2 for s, _, _ in client.messages)
        # The daemon stops and starts again: the same channel carries its new samples.
        d.close()
        time.sleep(0.5)
        d = daemon_session()
        d.put("gspd/fx/telemetry", json.dumps({**TEL, "seq": 20}))
        client.poll(1.0)
        assert [json.loads(p)["seq"] for s, _, p in client.messages if s == 1][-1] == 20
        # A client that leaves mid-stream costs nothing: the next one is served.
        client.close()
        for k in range(50):
            d.put("gspd/fx/telemetry", json.dumps({**TEL, "seq": 100 + k}))
        late = Client(bridge.port)
        late.poll(0.5)
        late.subscribe(7, late.channel("gspd/fx/telemetry")["id"])
        late.poll(0.3)
        d.put("gspd/fx/telemetry", json.dumps({**TEL, "seq": 200}))
        late.poll(1.0)
        assert [json.loads(p)["seq"] for s, _, p in late.messages if s == 7][-1] == 200
        late.close()
        d.close()
        assert bridge.counts["telemetry"] >= 55 and bridge.counts["bad_telemetry"] == 0
    finally:
        stop.set()
        pump.join(2)
        bridge.close()


def test_the_repo_layout_is_the_default_rigs_and_names_its_panels():
    pytest.importorskip("foxglove")
    from pathlib import Path

    from gspd.config import load_config
    from gspd.foxglove_layout import layout_json

    committed = (Path(__file__).resolve().parent.parent / "docs" / "foxglove-layout.json").read_text()
    rig = load_config()["rig"]["name"]
    assert committed.strip() == layout_json(rig), "docs/foxglove-layout.json is stale: gspd foxglove --layout docs/foxglove-layout.json"
    text = json.dumps(json.loads(committed))
    for panel in ("ThreeDee", "Plot", "StateTransitions"):
        assert f'"panelType": "{panel}"' in text
    assert f'gspd/{rig}/telemetry' in text and '"followTf": "base"' in text


def test_a_bad_port_is_a_one_line_error():
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "gspd", "foxglove", "--port", "70000", "--duration", "1"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 64 and "--port" in p.stderr and "Traceback" not in p.stderr


def test_without_the_sdk_the_bridge_and_the_layout_say_so_in_one_line(tmp_path):
    """A plain `pip install` has no foxglove-sdk: one line naming the extra, exit 69, no traceback."""
    import subprocess
    import sys

    stub = "import sys; sys.modules['foxglove'] = None; from gspd.cli import main; sys.exit(main(sys.argv[1:]))"
    for args in (["foxglove", "--duration", "1"], ["foxglove", "--layout", str(tmp_path / "l.json")]):
        p = subprocess.run([sys.executable, "-c", stub, *args], capture_output=True, text=True, timeout=60)
        assert p.returncode == 69, (args, p.stderr)
        assert "gspd[foxglove]" in p.stderr and "Traceback" not in p.stderr and p.stderr.strip().count("\n") == 0


@pytest.mark.hil
def test_the_bridge_serves_the_real_daemon_across_a_restart(tmp_path):
    """`gspd run` on the virtual rig, connecting to the bridge's zenoh endpoint: its telemetry reaches
    a Foxglove client; the daemon stops and starts again, and the same channel carries it again."""
    pytest.importorskip("foxglove")
    import signal

    from test_hil import Rig

    from gspd.foxglove_bridge import Bridge

    r = Rig(tmp_path)
    r.sub.close()  # the bridge listens where the test's subscriber did: the daemon connects to it
    bridge = Bridge("hil", listen=f"tcp/127.0.0.1:{r.port}", port=0)
    stop = threading.Event()
    pump = threading.Thread(target=lambda: [bridge.pump() for _ in iter(stop.is_set, True)], daemon=True)
    pump.start()
    try:
        client = Client(bridge.port)
        seen, last_seq = [], math.inf

        def new_daemon(since: int) -> list[dict]:
            """What this run's daemon published since `since`: from its first frame (its seq starts
            again below the last run's; the last run's final frames may still be on the way)."""
            got = [json.loads(p) for s, _, p in client.messages[since:] if s == 1]
            first = next((i for i, m in enumerate(got) if m["seq"] < last_seq), len(got))
            return got[first:]

        for run in range(2):
            r.start()
            end = time.monotonic() + 25
            while time.monotonic() < end and "gspd/hil/telemetry" not in [c["topic"] for c in client.channels.values()]:
                client.poll(0.2)
            ch = client.channel("gspd/hil/telemetry")
            if run == 0:
                client.subscribe(1, ch["id"])
            n0 = len(client.messages)
            end = time.monotonic() + 25  # a slow machine's start-up: SIGTERM before it would kill it unhandled
            while time.monotonic() < end and not new_daemon(n0):
                client.poll(0.2)
            client.poll(1.0)
            got = new_daemon(n0)
            assert got and all(m["mode"] in ("STARTING", "RUNNING", "SAFE") for m in got), run
            last_seq = got[-1]["seq"]
            seen.append(ch["id"])
            r.daemon.send_signal(signal.SIGTERM)
            assert r.daemon.wait(10) == 0
        assert seen[0] == seen[1]  # one channel across the restart
        assert bridge.counts["tf"] > 0 and bridge.counts["bad_telemetry"] == 0
        client.close()
    finally:
        stop.set()
        pump.join(2)
        bridge.close()
        r.sub = type("Closed", (), {"close": lambda self: None})()
        r.close()
