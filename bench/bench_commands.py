"""The command channel under a flood: the loop's start jitter with and without 1 kHz of commands.

Runs `gspd sim` and `gspd run` (commands on, loopback) on the virtual rig, records every tick's
jitter from the telemetry (decimation 1) in `--blocks` pairs of windows, one quiet, one while a
zenoh session fires `--rate` queries a second at gspd/<rig>/cmd/rate (`--seconds` of each kind in
all), and prints the p50/p99 of both and how the flood was answered. Target (issue 12): p99 with the flood within 10 % of without,
the control thread deployed as a lab deploys it (`--isolate --fifo 50`). `--key nothing` floods a key
nobody serves: the same load on the machine, none on the daemon (what the harness alone costs).
`--as-viewer` floods as a user the ACL refuses: what reading zenoh's refusals costs the loop.
Prints figures; not a pass/fail test.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_hil import free_port  # noqa: E402 - one helper for tests and benches
from gspd.cli import Parser, number  # noqa: E402 - gspd's argument checks: one line, exit 64


def main() -> None:
    ap = Parser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=number(float, 1.0), default=10.0, help="seconds of each kind, quiet and flooded")
    ap.add_argument("--blocks", type=number(int, 1, 1000), default=10, help="quiet and flooded windows alternate this many times")
    ap.add_argument("--rate", type=number(float, 0.0, 1e5, above=True), default=1000.0, help="commands a second in the flood")
    ap.add_argument("--key", default="cmd/rate", help="where under gspd/bench/ the flood goes: a key nobody serves (e.g. "
                    "'nothing') loads the machine alike but leaves the daemon out, and so tells its cost from the harness's")
    ap.add_argument("--as-viewer", action="store_true", help="secure the commands (a credentials file, the ACL) and flood as a "
                    "user the ACL refuses: zenoh drops every query, and the daemon reads each refusal from zenoh's log "
                    "(gspd.daemon.zenohlog) into its summed `refused` events")
    ap.add_argument("--configuration", default="pid", help="pid needs no design; idmpc/mixed designs first (≈ 1 min)")
    ap.add_argument("--fifo", type=number(int, 0, 99), default=0, help="realtime.sched_fifo_priority of the daemon's control thread, as a "
                    "lab deploys it (gspd.service allows it; needs CAP_SYS_NICE): 0 = normal scheduling")
    ap.add_argument("--isolate", action="store_true", help="the daemon's control thread pinned to the last CPU (realtime.cpu), "
                    "this bench and the virtual rig kept off it, as a lab keeps the loop's core for it (isolcpus; the "
                    "daemon's other threads may still use that core here)")
    a = ap.parse_args()
    import os

    import zenoh

    cpu, cpus = -1, sorted(os.sched_getaffinity(0))
    if a.isolate:
        if len(cpus) < 2:
            ap.error("--isolate needs two CPUs or more")
        cpu = cpus[-1]
        os.sched_setaffinity(0, set(cpus[:-1]))  # inherited by the virtual rig started below

    from gspd.telemetry import Subscriber, zenoh_config

    tmp = Path(tempfile.mkdtemp(prefix="gspd-bench-cmd-"))
    ep = f"tcp/127.0.0.1:{free_port()}"
    art = ""
    if "/" in a.configuration:
        subprocess.run([sys.executable, "-m", "gspd", "design", "--out", str(tmp / "c.json")], check=True, capture_output=True)
        art = f'artifact = "{tmp / "c.json"}"\n'
    (tmp / "sc.toml").write_text("[[base.sinusoid]]\naxis = 'roll'\namplitude_deg = 3.0\nfrequency_hz = 0.5\n")
    (tmp / "rig.toml").write_text(f'[rig]\nname = "bench"\n[ahrs]\nport = "run/ahrs"\n[servo]\nport = "run/servo"\n'
                                  f'[controller]\nconfiguration = "{a.configuration}"\n{art}[telemetry]\nlisten = "{ep}"\n'
                                  f'[commands]\nenabled = true\n'
                                  + (f'credentials_file = "{tmp / "creds.txt"}"\nusers = ["operator"]\n' if a.as_viewer else "")
                                  + f'[realtime]\nsched_fifo_priority = {a.fifo}\ncpu = {cpu}\n')
    auth = None
    if a.as_viewer:
        (tmp / "creds.txt").write_text("gspd:daemon-pw\noperator:op-pw\nviewer:view-pw\n")
        auth = {"user": "viewer", "password": "view-pw"}
        os.environ.update(GSPD_ZENOH_USER="viewer", GSPD_ZENOH_PASSWORD="view-pw")  # the Subscriber's login
    sim = subprocess.Popen([sys.executable, "-m", "gspd", "sim", "--scenario", str(tmp / "sc.toml"), "--run-dir", str(tmp / "run"),
                            "--duration", "0"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    while sim.stdout.readline().strip() != "ready":
        pass
    daemon = subprocess.Popen([sys.executable, "-m", "gspd", "run", "--config", str(tmp / "rig.toml")],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              preexec_fn=(lambda: os.sched_setaffinity(0, set(cpus))) if a.isolate else None)
    try:
        time.sleep(1.0)
        sub = Subscriber("bench", connect=ep)
        while not sub.latest("telemetry") or sub.latest("telemetry")[-1]["mode"] != "RUNNING":
            time.sleep(0.2)
        time.sleep(1.0)

        client = zenoh.open(zenoh_config({"mode": "peer", "listen": "", "connect": ep, "multicast_scouting": False}, auth))
        results: dict = {"sent": 0}

        def window(flood: bool, seconds: float) -> np.ndarray:
            n0 = len(sub.decoded("telemetry"))
            t0, handlers = time.monotonic(), []
            if flood:
                k = 0
                while time.monotonic() < t0 + seconds:  # 10 ms batches: the flood, not a spinning client, is measured
                    time.sleep(max(0.0, t0 + k / a.rate - time.monotonic()))
                    for _ in range(max(1, int(a.rate / 100))):
                        handlers.append(client.get(f"gspd/bench/{a.key}", payload=b'{"roll": 0.5}', timeout=3.0))
                        k += 1
            else:
                time.sleep(seconds)
            tel = sub.decoded("telemetry")[n0:]
            for h in handlers:  # after the window's ticks are taken: the wait for replies is not measured
                for x in h:
                    if x.ok is not None:
                        r = json.loads(x.ok.payload.to_bytes())["result"]
                        results[r] = results.get(r, 0) + 1
            results["sent"] += len(handlers)
            return np.array([m["tick"]["jitter_us"] for m in tel])

        # Quiet and flooded windows alternate, so the VM's own drift over the run (its speed changes
        # by 1.5x within minutes) falls on both alike; each side's p99 is over all its windows.
        block = a.seconds / a.blocks
        quiet_parts, flood_parts = [], []
        for _ in range(a.blocks):
            quiet_parts.append(window(False, block))
            flood_parts.append(window(True, block))
        client.close()
        quiet, flood, answered = np.concatenate(quiet_parts), np.concatenate(flood_parts), results
        for name, j in (("quiet", quiet), (f"flood {a.rate:.0f}/s", flood)):
            print(f"{name:12s} ticks {len(j):5d}  jitter p50 {np.percentile(j, 50):6.0f} µs  p99 {np.percentile(j, 99):6.0f} µs  "
                  f"max {j.max():6.0f} µs")
        print(f"flood answered: {answered}")
        if a.as_viewer:
            time.sleep(1.5)  # the last second's refusals
            refused = [e for e in sub.decoded("event") if e["kind"] == "refused"]
            print(f"refused events: {len(refused)}, summing {sum(e['count'] for e in refused)} refusals "
                  f"({sorted({(e['by'], e['user'], e['reason']) for e in refused})})")
        print(f"p99 with the flood / without: {np.percentile(flood, 99) / np.percentile(quiet, 99):.2f}")
        sub.close()
    finally:
        for p in (daemon, sim):
            p.terminate()
            p.wait(10)


if __name__ == "__main__":
    main()
