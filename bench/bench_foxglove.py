"""`gspd foxglove` at the full telemetry rate: zenoh put → WebSocket message latency and the bridge's CPU.

The bench plays the daemon: it listens on a zenoh endpoint and puts telemetry records at `--rate`
Hz (200: the loop rate, decimation 1), each stamped with its wall-clock put time; the bridge runs
as its own process (`gspd foxglove --connect`), and a Foxglove WebSocket client here subscribes to
the telemetry channel and takes receive − put per message. Reports p50/p99/max latency and the
bridge's CPU (% of one core, from /proc). Targets (issue 15): p99 ≤ 20 ms, CPU ≤ 15 % at 200 Hz.
Prints figures; not a pass/fail test.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from gspd.cli import Parser, number  # noqa: E402 - gspd's argument checks: one line, exit 64

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))


def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    ap = Parser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=number(float, 1.0), default=20.0)
    ap.add_argument("--rate", type=number(float, 1.0, 10000.0), default=200.0)
    args = ap.parse_args()
    import zenoh

    from gspd.telemetry import zenoh_config
    from test_foxglove import TEL, Client

    zport, wport = free_port(), free_port()
    pub = zenoh.open(zenoh_config({"mode": "peer", "listen": f"tcp/127.0.0.1:{zport}", "connect": "", "multicast_scouting": False}))
    bridge = subprocess.Popen([sys.executable, "-m", "gspd", "foxglove", "--rig", "bench", "--connect", f"tcp/127.0.0.1:{zport}",
                               "--port", str(wport), "--duration", str(args.seconds + 10)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    time.sleep(3.0)
    key = "gspd/bench/telemetry"
    pub.put(key, json.dumps({**TEL, "t_put_ns": time.time_ns()}))
    client = Client(wport)
    client.poll(1.0)
    client.subscribe(1, client.channel(key)["id"])
    client.poll(0.5)
    client.messages.clear()
    client.received.clear()
    period = 1.0 / args.rate
    c0, t0 = cpu_s(bridge.pid), time.monotonic()
    n = int(args.seconds * args.rate)
    for k in range(n):
        target = t0 + k * period
        while time.monotonic() < target:
            client.poll(0.0005)
        pub.put(key, json.dumps({**TEL, "seq": k, "t_put_ns": time.time_ns()}))
    client.poll(1.0)
    wall, cpu = time.monotonic() - t0, cpu_s(bridge.pid) - c0
    lat = [(recv - json.loads(p)["t_put_ns"]) / 1e6 for recv, p in client.received]
    client.close()
    bridge.terminate()
    bridge.wait(10)
    pub.close()
    a = np.array(lat)
    print(f"{len(a)} of {n} messages at {args.rate:g} Hz: latency zenoh put -> WebSocket receive p50 {np.percentile(a, 50):.2f} ms, "
          f"p99 {np.percentile(a, 99):.2f} ms, max {a.max():.2f} ms; bridge CPU {100 * cpu / wall:.1f} % of one core")


if __name__ == "__main__":
    main()
