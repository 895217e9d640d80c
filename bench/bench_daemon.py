"""A real-time run of the daemon at 200 Hz against the virtual rig (both as processes, on ptys).

Reports missed deadlines, start jitter (p50, p99, max), latency from AHRS frame arrival to servo
bytes written (p50, p99), the daemon's CPU % and its RSS after start-up and at the end. Targets
(issue 5): no missed deadlines, p99 jitter <= 500 us, p99 frame-to-command <= 2 ms, RSS growth
<= 1 MB over 10 minutes (run with --seconds 600 for that one). Prints figures; not a pass/fail test.
First, when rt-tests' oslat is installed, it measures how long this machine keeps a spinning C
thread at SCHED_FIFO off its CPU: on a shared VM that, not the daemon, bounds the worst ticks.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from gspd.cli import Parser, number  # noqa: E402 - gspd's argument checks: one line, exit 64

ROOT = Path(__file__).resolve().parent.parent


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def platform_baseline(seconds: float, priority: int) -> dict | None:
    """The longest a spinning C thread at SCHED_FIFO is kept off CPU 0 here (oslat, rt-tests): no
    daemon can wake more punctually than this machine lets a thread run."""
    if shutil.which("oslat") is None:
        print("(no oslat on this machine: `apt-get install rt-tests` to measure the platform's own latency)")
        return None
    r = subprocess.run(["oslat", "--cpu-list", "0", "-f", str(priority), "-D", f"{seconds:.0f}"], capture_output=True, text=True)
    out = {}
    for line in r.stdout.splitlines():
        key, _, val = line.strip().partition(":")
        if key in ("Maximum", "Average") and val.strip():
            out[key.lower()] = float(val.split()[0])
    return out or None


def main() -> None:
    ap = Parser()
    ap.add_argument("--seconds", type=number(float, 5.0), default=60.0)
    ap.add_argument("--configuration", default="idmpc/mixed")
    ap.add_argument("--fifo", type=number(int, 0, 99), default=0, help="realtime.sched_fifo_priority for the control thread (needs root/CAP_SYS_NICE)")
    ap.add_argument("--spin-us", type=number(float, 0.0, 5000.0), default=200.0, help="realtime.spin_us")
    ap.add_argument("--switch-s", type=number(float, 1e-5, 0.1), default=0.0005, help="realtime.switch_interval_s")
    ap.add_argument("--telemetry", default="peer", choices=("peer", "off"))
    ap.add_argument("--guard", default="on", choices=("on", "off"),
                    help="guard.enabled: on the demo scenario the loop guard hands the double loop to the PID within a second; "
                         "off times the double loop itself")
    ap.add_argument("--pin", action="store_true", help="control thread on CPU 0, the simulator on CPU 1 (an isolated core, as on the lab PC)")
    ap.add_argument("--baseline-s", type=number(float, 0.0), default=10.0,
                    help="first measure the machine itself: oslat (rt-tests) spins a C thread at SCHED_FIFO on CPU 0 "
                         "beside the simulator for this long and reports the longest interruption; 0 = skip")
    ap.add_argument("--record", action="store_true",
                    help="run `gspd record` against the daemon throughout (a lab's usual set-up): the telemetry thread then "
                         "really serializes and sends every record, and its GIL share shows in the jitter")
    ap.add_argument("--verbose", action="store_true", help="print the daemon's overrun events (compute and wake-up lateness of each)")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="gspd-bench-"))
    art = tmp / "controller.json"
    subprocess.run([sys.executable, "-m", "gspd", "design", "--out", str(art)], check=True, capture_output=True)
    (tmp / "rig.toml").write_text(f'[ahrs]\nport = "run/ahrs"\n[servo]\nport = "run/servo"\n[controller]\nartifact = "{art}"\n'
                                  f'configuration = "{a.configuration}"\n[telemetry]\nlisten = "tcp/127.0.0.1:17511"\nmode = "{a.telemetry}"\n'
                                  f'[realtime]\nsched_fifo_priority = {a.fifo}\ncpu = {0 if a.pin else -1}\nspin_us = {a.spin_us}\nswitch_interval_s = {a.switch_s}\n'
                                  f'[guard]\nenabled = {"true" if a.guard == "on" else "false"}\n')
    sim_log = (tmp / "sim.log").open("w")  # a file, not a pipe: a full pipe would stall the simulator
    sim = subprocess.Popen((["taskset", "-c", "1"] if a.pin else []) + [sys.executable, "-m", "gspd", "sim", "--scenario", str(ROOT / "sim/scenarios/demo.toml"),
                            "--run-dir", str(tmp / "run"), "--duration", "0"], stdout=sim_log, stderr=subprocess.STDOUT, text=True)
    while "ready" not in (tmp / "sim.log").read_text():
        time.sleep(0.05)
    baseline = platform_baseline(a.baseline_s, max(a.fifo, 1)) if a.baseline_s > 0 else None
    d = subprocess.Popen([sys.executable, "-m", "gspd", "run", "--config", str(tmp / "rig.toml"), "--duration", str(a.seconds)],
                         stderr=subprocess.PIPE, text=True)
    rec = None
    if a.record:
        rec = subprocess.Popen([sys.executable, "-m", "gspd", "record", "--out", str(tmp / "run.mcap"), "--rig", "kntu",
                                "--connect", "tcp/127.0.0.1:17511"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(3.0)
    rss0, cpu0, t0 = rss_kb(d.pid), cpu_s(d.pid), time.monotonic()
    time.sleep(max(0.0, a.seconds - 4.0))
    rss1, cpu1, t1 = rss_kb(d.pid), cpu_s(d.pid), time.monotonic()
    _, err = d.communicate(timeout=30)
    if rec is not None:
        rec.send_signal(signal.SIGINT)
        rec.wait(30)
        print(f"  recorded {(tmp / 'run.mcap').stat().st_size / 1e6:.1f} MB of telemetry to {tmp / 'run.mcap'}")
    safes = [l.split("reason=", 1)[1].split()[0] for l in err.splitlines() if "gspd: transition:" in l and "to=SAFE" in l]
    if safes:
        print(f"  SAFE episodes: {len(safes)} ({', '.join(sorted(set(safes)))})")
    degraded = [l for l in err.splitlines() if "gspd: transition:" in l and "to=DEGRADED" in l]
    if degraded:
        t = degraded[0].split("t=", 1)[1].split()[0]
        print(f"  DEGRADED at t = {t} s: the loop guard handed the gimbal to the PID (the figures after it are the PID's)")
    if a.verbose:
        print("\n".join(l for l in err.splitlines() if "gspd: overrun:" in l))
    sim.send_signal(signal.SIGTERM)
    sim.wait(30)
    summary = json.loads(next(l for l in err.splitlines() if "run summary:" in l).split("run summary: ", 1)[1])
    j, lat, c = summary["jitter_us"], summary.get("latency_us", {}), summary["compute_us"]
    print(f"daemon on the virtual rig, {a.configuration}, SCHED_FIFO {a.fifo or 'off'}{', pinned' if a.pin else ''}, "
          f"telemetry {a.telemetry}{' + gspd record' if a.record else ''}, {a.seconds:.0f} s at 200 Hz: {summary['ticks']} ticks, "
          f"missed deadlines {summary['missed_deadlines']} ({summary['overruns']} overrun ticks)")
    print(f"  start jitter p50 {j['p50']:.0f} us, p99 {j['p99']:.0f} us, max {j['max']:.0f} us")
    print(f"  compute p50 {c['p50']:.0f} us, p99 {c['p99']:.0f} us, max {c['max']:.0f} us")
    if lat:
        print(f"  AHRS frame arrival -> servo bytes written: p50 {lat['p50']:.0f} us, p99 {lat['p99']:.0f} us")
    if baseline:
        print(f"  platform (oslat, {a.baseline_s:.0f} s beside the simulator): a spinning C thread at SCHED_FIFO on CPU 0 "
              f"was kept off it for up to {baseline['maximum'] / 1000:.1f} ms")
    print(f"  CPU {100 * (cpu1 - cpu0) / (t1 - t0):.1f} % of one core; RSS {rss0 / 1024:.1f} MB after start-up, "
          f"{rss1 / 1024:.1f} MB at the end ({(rss1 - rss0) / 1024:+.2f} MB over {t1 - t0:.0f} s)")


if __name__ == "__main__":
    main()
