"""pyserial clients against `gspd sim` over real ptys: what a host on the lab PC would see."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial

from firmware_protocol import ssc32, yei3space as y

pytestmark = pytest.mark.hil


class Sim:
    def __init__(self, tmp_path: Path, scenario: str, duration: float):
        self.run_dir = tmp_path / "run"
        path = tmp_path / "scenario.toml"
        path.write_text(scenario)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "gspd", "sim", "--scenario", str(path), "--run-dir", str(self.run_dir), "--duration", str(duration)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        lines = []
        while True:
            line = self.proc.stdout.readline()
            assert line, f"sim exited early: {self.proc.stderr.read()}"
            lines.append(line)
            if line.strip() == "ready":
                break
        self.t0 = time.monotonic()
        self.paths = dict(l.strip().split(": ", 1) for l in lines if ": " in l)

    def now(self) -> float:
        return time.monotonic() - self.t0

    def close(self) -> str:
        self.proc.terminate()
        out, err = self.proc.communicate(timeout=10)
        return out + err


@pytest.fixture
def sim(tmp_path):
    sims = []

    def start(scenario: str = "", duration: float = 30.0) -> Sim:
        s = Sim(tmp_path, scenario, duration)
        sims.append(s)
        return s

    yield start
    for s in sims:
        s.close()


def port(path: str, baud: int = 115200, timeout: float = 0.5) -> serial.Serial:
    return serial.Serial(path, baud, timeout=timeout)


def start_stream(a: serial.Serial, slots, interval_us: int) -> y.StreamDecoder:
    """Program header, slots and timing, start with 0xF9, consume the start reply."""
    flags = y.HEADER_GSPD
    for cmd in (y.encode_command(0xDD, flags), y.encode_command(0x50, *y.pad_slots(slots)),
                y.encode_command(0x52, interval_us, 0xFFFFFFFF, 0)):
        a.write(cmd)
    a.write(y.encode_command(0x55, header=True))
    start = y.ReplyDecoder(0x55, flags)
    start.receive_data(a.read(y.header_size(flags)))
    assert start.next_event().header.echo == 0x55
    return y.StreamDecoder(slots, flags)


def test_prints_paths_and_state_lines(sim):
    s = sim("", duration=2.5)
    assert s.paths == {"ahrs": str(s.run_dir / "ahrs"), "servo": str(s.run_dir / "servo")}
    assert os.path.islink(s.paths["ahrs"]) and os.path.islink(s.paths["servo"])
    out, _ = s.proc.communicate(timeout=10)
    assert s.proc.returncode == 0
    states = [l for l in out.splitlines() if l.startswith("t=")]
    assert len(states) == 2 and "platform[" in states[0]
    assert not os.path.exists(s.paths["ahrs"])  # cleaned up on exit


def test_tared_euler_ascii_and_binary(sim):
    s = sim("[[base.step]]\naxis = 'pitch'\nat = 0.0\namplitude_deg = 12.0\n")
    a = port(s.paths["ahrs"])
    time.sleep(0.2)
    a.write(y.encode_ascii_command(7))
    pitch = float(a.readline().decode().split(",")[0])
    assert abs(pitch - 0.2094) < 0.01  # 12° untared
    a.write(y.encode_ascii_command(96))  # tare: nothing printed
    time.sleep(0.05)
    a.write(y.encode_ascii_command(1))
    line = a.readline()
    assert line.endswith(b"\r\n") and len(line.split(b",")) == 3
    assert all(abs(float(v)) < 0.01 for v in line.split(b","))
    a.write(y.encode_command(1))
    dec = y.ReplyDecoder(1)
    dec.receive_data(a.read(12))
    assert all(abs(v) < 0.01 for v in dec.next_event().values)


def test_streaming_interval_within_5_percent(sim):
    s = sim()
    a = port(s.paths["ahrs"], timeout=0.05)
    dec = start_stream(a, [1, 0x26], 10000)
    arrivals = []
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        data = a.read(max(1, a.in_waiting))
        now = time.monotonic()
        arrivals += [now] * len(dec.feed(data))
    a.write(y.encode_command(0x56))
    n = len(arrivals)
    interval = (arrivals[-1] - arrivals[0]) / (n - 1)
    assert interval == pytest.approx(0.010, rel=0.05)
    assert dec.stats.errors == 0


def test_ssc32_move_then_qp_and_ver(sim):
    s = sim()
    b = port(s.paths["servo"])
    b.write(ssc32.encode_pulses([1500, 1620, 1380]))
    time.sleep(0.06)  # next 20 ms frame
    b.write(ssc32.encode_query_pulses([0, 1, 2]))
    assert ssc32.decode_pulses(b.read(3)) == [1500, 1620, 1380]
    b.write(ssc32.encode_version())
    assert ssc32.decode_version(b.read_until(b"\r")) == "SSC32-V2.50USB"


def _round_trip(b: serial.Serial, line: bytes, n: int) -> float:
    b.reset_input_buffer()
    t = time.monotonic()
    b.write(line)
    got = b.read(n)
    assert len(got) == n
    return time.monotonic() - t


def test_an_ssc32_at_another_baud_than_the_host_reads_garbage(sim):
    """The SSC-32 is a UART behind its FTDI: a host that opens the port at another rate than the
    board's writes and reads framing garbage (the pty shares the host's termios with the rig). The
    SSC-32U ships at 9600; at 115200 its VER goes unanswered, at 9600 it answers. The YEI's CDC-ACM
    port has no rate: any baud reads it."""
    s = sim("[servo]\nbaud = 9600\n")
    wrong = port(s.paths["servo"], 115200, timeout=0.3)
    wrong.write(ssc32.encode_version())
    assert wrong.read_until(b"\r") == b""
    wrong.baudrate = 9600
    wrong.write(ssc32.encode_cancel() + ssc32.encode_version())
    assert ssc32.decode_version(wrong.read_until(b"\r")) == "SSC32-V2.50USB"
    a = port(s.paths["ahrs"], 9600, timeout=0.5)
    a.write(y.encode_command(0xDF))
    assert len(a.read(12)) == 12


def test_baud_pacing_measured(sim):
    slow = sim("[servo]\nbaud = 9600\n")
    b = port(slow.paths["servo"], 9600, timeout=1.0)
    b.write(ssc32.encode_pulses([1500, 1500, 1500]))
    time.sleep(0.1)
    move = b"#0P1500T500#1P1500T500#2P1500T500\r"
    # 34 + 4 bytes to the board, 1 byte back, at 1.04 ms a byte, plus the 600 µs TX delay: ≈ 41 ms.
    took = min(_round_trip(b, move + b"QP0\r", 1) for _ in range(3))
    assert 0.039 < took < 0.060
    fast = sim("")
    f = port(fast.paths["servo"], 115200, timeout=1.0)
    quick = min(_round_trip(f, move + b"QP0\r", 1) for _ in range(3))
    assert quick < 0.015 and quick < took / 3


FAULTS = """
[[faults]]
at = 1.0
duration = 0.6
device = "ahrs"
kind = "stall"
[[faults]]
at = 2.2
duration = 0.5
device = "ahrs"
kind = "garbage"
bytes_per_s = 3000.0
[[faults]]
at = 3.3
duration = 0.5
device = "ahrs"
kind = "bitflip"
probability = 0.02
[[faults]]
at = 4.4
duration = 0.5
device = "ahrs"
kind = "drop"
probability = 0.02
[[faults]]
at = 5.5
duration = 0.6
device = "ahrs"
kind = "unplug"
[[faults]]
at = 1.0
duration = 0.1
device = "servo"
kind = "reset"
"""


def test_every_fault_kind_is_observable(sim):
    s = sim(FAULTS, duration=12.0)
    a = port(s.paths["ahrs"], timeout=0.02)
    b = port(s.paths["servo"])
    b.write(ssc32.encode_pulses([1600, 1500, 1500]))
    dec = start_stream(a, [1, 0x26], 5000)
    log = []  # (t, frames, skipped, checksum, lost)
    while s.now() < 5.4:
        frames = dec.feed(a.read(max(1, a.in_waiting)))
        st = dec.stats
        log.append((s.now(), len(frames), st.skipped_bytes, st.checksum_errors, st.lost_packets))

    def rise(col, t0, t1):
        """How much counter `col` grew between t0 and t1."""
        at = lambda t: max((row[col] for row in log if row[0] <= t), default=0)
        return at(t1) - at(t0)

    stalled = [row for row in log if 1.15 < row[0] < 1.5]
    assert stalled and sum(row[1] for row in stalled) == 0, "stall: no frames"
    assert rise(2, 0.0, 2.2) == 0 and rise(3, 0.0, 3.3) == 0, "no errors before the corrupting faults"
    assert rise(2, 2.2, 2.9) > 0, "garbage: skipped bytes"
    assert rise(3, 3.3, 4.0) > 0, "bitflip: checksum errors"
    assert rise(4, 4.4, 5.1) > 0, "drop: lost packets"
    assert sum(row[1] for row in log if 5.0 < row[0] < 5.4) > 50, "recovered after the drop window"
    # servo reset at 1.0: the board forgot its pulses
    b.write(ssc32.encode_query_pulses([0, 1, 2]))
    assert ssc32.decode_pulses(b.read(3)) == [0, 0, 0]
    # unplug at 5.5: the path vanishes, the open port fails, the path comes back at 6.1
    while s.now() < 5.8:
        time.sleep(0.01)
    assert not os.path.exists(s.paths["ahrs"])
    with pytest.raises(serial.SerialException):
        for _ in range(10):
            a.read(100)
            a.write(b"\x00")
    while s.now() < 6.4:
        time.sleep(0.01)
    assert os.path.exists(s.paths["ahrs"])
    a2 = port(s.paths["ahrs"])
    a2.write(y.encode_command(0xDE))
    assert a2.read(4) == b"\x00\x00\x00\x00"  # replugged: USB power cycle, header back to default


def test_a_sim_that_falls_behind_real_time_says_how_far(tmp_path, monkeypatch):
    """One pass of the serve loop 30 ms late (a loaded host): the second it fell in reports it (the
    caller sets lag_s back to 0 once it has said it, as `gspd sim` does)."""
    from sim import server as srv
    from sim.lockstep import Lockstep
    from sim.scenario import load_scenario

    calls = {"n": 0}

    def clock():  # 1 ms a pass, and one gap of 30 ms at 1.5 s
        calls["n"] += 1
        return 1000.0 + calls["n"] * 0.001 + (0.030 if calls["n"] > 1500 else 0.0)

    monkeypatch.setattr(srv.time, "monotonic", clock)
    server = srv.RigServer(Lockstep(load_scenario(None)), tmp_path / "run")
    monkeypatch.setattr(server, "_wait", lambda period: None)
    seen = []

    def each(rig):
        seen.append(round(server.lag_s, 4))
        server.lag_s = 0.0

    server.serve(duration=3.0, every_second=each)
    assert len(seen) >= 2 and seen[0] <= 0.0011 and seen[1] == pytest.approx(0.031, abs=0.0005)
    assert max(seen[1:2]) > srv.LAG_S > max(seen[2:] + [seen[0]])
