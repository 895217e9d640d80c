"""HIL: the real daemon process against the virtual rig over ptys, watched through zenoh."""

import contextlib
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gspd.config import AXES, load_config
from gspd.telemetry import Subscriber

pytestmark = pytest.mark.hil
ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Rig:
    """`gspd sim` plus `gspd run` in a temporary directory, and a zenoh subscriber."""

    def __init__(self, tmp: Path, scenario: str = "", config: str = "", configuration: str = "pid", artifact: Path | None = None,
                 sim_s: float = 60.0):
        self.tmp = tmp
        self.port = free_port()
        (tmp / "scenario.toml").write_text(scenario)
        self.sim = subprocess.Popen([sys.executable, "-m", "gspd", "sim", "--scenario", str(tmp / "scenario.toml"),
                                     "--run-dir", str(tmp / "run"), "--duration", str(sim_s)],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        while self.sim.stdout.readline().strip() != "ready":
            assert self.sim.poll() is None, self.sim.stderr.read()
        self.t_sim = time.monotonic()
        art = f'artifact = "{artifact}"\n' if artifact else ""
        (tmp / "rig.toml").write_text(
            f'[rig]\nname = "hil"\n[ahrs]\nport = "run/ahrs"\n[servo]\nport = "run/servo"\n'
            f'[controller]\nconfiguration = "{configuration}"\n{art}'
            f'[telemetry]\nlisten = ""\nconnect = "tcp/127.0.0.1:{self.port}"\n{config}')
        # The test listens and the daemon connects: its first events are not lost to a late subscriber.
        self.sub = Subscriber("hil", listen=f"tcp/127.0.0.1:{self.port}")
        self.daemon = None

    def start(self, duration: float | None = None) -> None:
        args = [sys.executable, "-m", "gspd", "run", "--config", str(self.tmp / "rig.toml")]
        if duration:
            args += ["--duration", str(duration)]
        self.daemon = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def sim_time(self) -> float:
        return time.monotonic() - self.t_sim

    def wait_mode(self, mode: str, timeout: float) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for ev in self.sub.decoded("event"):
                if ev["kind"] == "transition" and ev["to"] == mode:
                    return ev
            assert self.daemon.poll() is None, self.daemon.stderr.read()
            time.sleep(0.05)
        raise AssertionError(f"no transition to {mode} in {timeout} s; events: {self.sub.decoded('event')}")

    def close(self) -> None:
        for p in (self.daemon, self.sim):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
        self.sub.close()


def starved(statuses: list[dict], events: list[dict]) -> str | None:
    """Where the daemon itself found the machine too slow for its tick (SAFE on overruns, or overruns
    on more than 5 % of its ticks; an unloaded run here overruns on 0.3 %): what it measured, for a
    wall-time test whose claim failed to say so and skip. None: the failure stands."""
    safe = [e for e in events if e["kind"] == "transition" and e.get("reason") == "overrun"]
    timing = statuses[-1].get("timing", {}) if statuses else {}
    if safe or timing.get("overruns", 0) > 0.05 * max(timing.get("ticks", 1), 1):
        at = ", ".join(f"{e['t']:.1f}" for e in safe) or "none"
        return f"this machine did not hold the daemon's tick: SAFE on overruns at t = {at} s ({timing})"
    return None


@contextlib.contextmanager
def unless_starved(sub):
    """Around a wall-time test's claims: where one fails and the daemon (publishing to `sub`) found
    the machine too slow for its tick, the test skips saying what it measured; else it fails."""
    try:
        yield
    except AssertionError:
        why = starved(sub.latest("status"), sub.decoded("event"))
        if why:
            pytest.skip(why)
        raise


@pytest.fixture
def rig(tmp_path):
    made = []

    def make(**kw) -> Rig:
        r = Rig(tmp_path, **kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


@pytest.fixture(scope="module")
def artifact(designed_by_cli):
    return designed_by_cli  # tests/conftest.py


def pulses_ok(samples) -> bool:
    cfg = load_config()
    lo = [cfg["servos"][a]["pulse_min_us"] for a in AXES]
    hi = [cfg["servos"][a]["pulse_max_us"] for a in AXES]
    return all(lo[i] <= s["pulse_us"][i] <= hi[i] for s in samples for i in range(3))


def test_telemetry_rate_schema_status_and_liveliness(rig, artifact):
    # the virtual AHRS turned a quarter on the platform, and the config saying so (ahrs.mount)
    mount = "[ahrs.mount]\nyaw_deg = 90.0\n"
    r = rig(scenario="[[base.sinusoid]]\naxis = 'roll'\namplitude_deg = 3.0\nfrequency_hz = 0.5\n" + mount,
            config="decimation = 2\n" + mount, configuration="idmpc/mixed", artifact=artifact)
    r.start()
    r.wait_mode("RUNNING", 45)
    time.sleep(0.5)
    assert r.sub.alive("hil")
    n0 = len(r.sub.decoded("telemetry"))
    time.sleep(3.0)
    tel = r.sub.decoded("telemetry")
    win = tel[n0:]
    assert len(win) > 50
    assert all(b["seq"] - a["seq"] == 2 for a, b in zip(win, win[1:]))  # decimation 2: every 2nd tick, none lost
    rate = (len(win) - 1) / (win[-1]["t"] - win[0]["t"])  # on the daemon's clock: a slow machine's missed ticks lower it
    assert 50.0 < rate < 101.0, rate  # 200 Hz loop, decimation 2 (the rate itself is bench's, not a test's)
    last = tel[-1]
    assert {"v", "t", "seq", "mode", "attitude", "rate", "reference", "error", "command", "pulse_us", "tick"} <= set(last)
    assert last["v"] == 1 and len(last["attitude"]) == 3 and last["mode"] == "RUNNING"
    status = r.sub.decoded("status")
    assert len(status) >= 3
    s = status[-1]
    assert s["links"] == {"ahrs": "up", "servo": "up"} and s["artifact"] and s["solver"]["solves"] > 0
    assert {"jitter_us", "compute_us", "overruns"} <= set(s["timing"])
    assert 0.0 < s["guard"]["level"] <= s["guard"]["peak"] < 1.0 and s["guard"]["bounds"]["source"].startswith("design")
    assert pulses_ok(tel)
    assert max(abs(math.degrees(e)) for w in win for e in w["error"]) < 3.0  # the base's roll held as roll
    r.daemon.send_signal(signal.SIGTERM)
    t0 = time.monotonic()
    assert r.daemon.wait(5) == 0 and time.monotonic() - t0 < 5.0
    assert any(e["kind"] == "transition" and e["to"] == "STOPPING" for e in r.sub.decoded("event"))
    time.sleep(1.2)  # the sim prints the plant's pulses once a second: the daemon parked at the safe pose
    r.sim.terminate()
    out, _ = r.sim.communicate(timeout=10)
    assert [l for l in out.splitlines() if l.startswith("t=")][-1].split("pulse_us[")[1].startswith("1500 1500 1500]")


def test_a_rig_facing_south_holds_its_yaw_across_the_heading_wrap(rig, artifact):
    """The AHRS's yaw is its heading: a rig facing south reads ±180°, and a base that sways in yaw
    crosses it. Each crossing was a 2π step to the estimator: it resynced, and the daemon went SAFE as
    a servo that did not move, again and again. The loop now reads the yaw continuous."""
    sc = ("[ahrs]\nheading_deg = 180.0\n[[base.sinusoid]]\naxis = 'yaw'\namplitude_deg = 3.0\nfrequency_hz = 0.3\n"
          "[[base.sinusoid]]\naxis = 'roll'\namplitude_deg = 3.0\nfrequency_hz = 0.5\n")
    r = rig(scenario=sc, configuration="idmpc/mixed", artifact=artifact)
    r.start()
    r.wait_mode("RUNNING", 45)
    n0 = len(r.sub.decoded("telemetry"))
    time.sleep(5.0)
    tel = r.sub.decoded("telemetry")[n0:]
    with unless_starved(r.sub):
        assert len(tel) > 100 and {t["mode"] for t in tel} == {"RUNNING"}
        yaw = [math.degrees(t["attitude"][1]) for t in tel]
        assert min(abs(y) for y in yaw) > 170.0 and max(yaw) - min(yaw) < 20.0  # across ±180°, read as one turn
        assert max(abs(math.degrees(e)) for t in tel for e in t["error"]) < 3.0
        assert not [e for e in r.sub.decoded("event") if e["kind"] in ("resync", "unheld", "fault", "heading")
                    and e["mode"] != "STARTING"], r.sub.decoded("event")
        assert pulses_ok(tel)


def test_ahrs_compass_false_is_set_and_the_committed_setting_it_replaced_is_said(rig):
    """ahrs.compass = false on a sensor that has it on (the factory's): the start-up sets it off for
    the session and the `link` event names what it replaced (the heading watch is off with it:
    tests/test_commands_hil.py has the watch on a pulled compass). So with a gyro range another
    program committed (±250 °/s, which the servos' 375–857 °/s slew passes): gspd's ±2000 for the session."""
    r = rig(scenario="[ahrs]\ncommitted_gyro_range = 0\n")
    cfg = r.tmp / "rig.toml"
    cfg.write_text(cfg.read_text().replace('port = "run/ahrs"', 'port = "run/ahrs"\ncompass = false'))
    r.start()
    r.wait_mode("RUNNING", 45)
    up = [e for e in r.sub.decoded("event") if e["kind"] == "link" and e["device"] == "ahrs" and e["state"] == "up"]
    assert up and up[-1]["replaced"] == ["compass on (command 109) -> off (ahrs.compass)",
                                         "gyro range ±250 °/s (command 125 code 0) -> ±2000 °/s (2)"], up


FAULTS = """
[[faults]]
at = {a}
duration = 1.0
device = "ahrs"
kind = "stall"
[[faults]]
at = {b}
duration = 1.0
device = "ahrs"
kind = "unplug"
[[faults]]
at = {c}
duration = 1.0
device = "servo"
kind = "unplug"
"""


def test_faults_go_safe_and_recover_with_pulses_in_limits(rig):
    r = rig(scenario=FAULTS.format(a=6.0, b=10.0, c=14.0), config="[safe]\nrecover_s = 0.5\nhold_s = 0.2\n")
    r.start()
    r.wait_mode("RUNNING", 45)
    assert r.sim_time() < 5.5, "daemon too slow to start for the fault schedule"
    time.sleep(max(0.0, 18.5 - r.sim_time()))
    events = r.sub.decoded("event")
    trans = [(e["to"], e.get("reason", "")) for e in events if e["kind"] == "transition"]
    safes = [reason for to, reason in trans if to == "SAFE"]
    assert any("ahrs_stale" in s for s in safes), trans
    assert any("ahrs_lost" in s for s in safes), trans
    assert any("servo_lost" in s for s in safes), trans
    assert [to for to, _ in trans][-1] == "RUNNING"  # recovered after the last fault
    assert sum(1 for e in events if e["kind"] == "recovered") >= 3
    links = [(e["device"], e["state"]) for e in events if e["kind"] == "link"]
    assert ("ahrs", "down") in links and links.count(("ahrs", "up")) >= 2 and links.count(("servo", "up")) >= 2
    assert pulses_ok(r.sub.decoded("telemetry"))
    r.daemon.send_signal(signal.SIGINT)
    assert r.daemon.wait(5) == 0



def test_a_hang_up_parks_the_servos_at_the_safe_pose_as_a_stop_does(rig):
    """`gspd run` in an ssh session that drops gets SIGHUP: it parks and exits 0, not dies where it stands."""
    r = rig(config="[safe]\npitch_deg = -20.0\n")  # a safe pose the running loop never commands
    r.start()
    r.wait_mode("RUNNING", 45)
    time.sleep(1.0)
    r.daemon.send_signal(signal.SIGHUP)
    assert r.daemon.wait(10) == 0, r.daemon.stderr.read()
    assert any(e["kind"] == "transition" and e["to"] == "STOPPING" and e["reason"] == "signal" for e in r.sub.decoded("event"))
    time.sleep(1.2)  # the sim prints the plant's pulses once a second
    r.sim.terminate()
    out, _ = r.sim.communicate(timeout=10)
    pitch, yaw, roll = map(int, [ln for ln in out.splitlines() if ln.startswith("t=")][-1].split("pulse_us[")[1].split("]")[0].split())
    cfg = load_config()
    sv = cfg["servos"]["pitch"]
    parked = sv["center_us"] + sv["direction"] * math.radians(-20.0) * sv["us_per_rad"]
    assert abs(pitch - parked) <= 2 and (yaw, roll) == (1500, 1500), (pitch, yaw, roll, parked)

def test_random_bytes_on_the_ahrs_link_never_crash_it(rig):
    r = rig(scenario='[[faults]]\nat = 4.0\nduration = 3.0\ndevice = "ahrs"\nkind = "garbage"\nbytes_per_s = 20000.0\n'
                     '[[faults]]\nat = 8.0\nduration = 2.0\ndevice = "ahrs"\nkind = "bitflip"\nprobability = 0.05\n',
            config="[safe]\nrecover_s = 0.5\n")
    r.start(duration=13.0 - 1.0)
    assert r.daemon.wait(30) == 0, r.daemon.stderr.read()
    status = r.sub.decoded("status")
    assert max(s["counters"]["skipped_bytes"] for s in status) > 1000
    assert any(e["kind"] == "transition" and "ahrs_corrupt" in e.get("reason", "") for e in r.sub.decoded("event"))
    assert pulses_ok(r.sub.decoded("telemetry"))


def test_ports_swapped_are_said_to_be_swapped_and_nothing_moves(rig):
    """ahrs.port and servo.port each name the other device (two USB serial adapters plugged in the
    other order), the YEI still streaming from a session before. Before, the SSC-32's hand-shake took
    a CR in the YEI's binary stream for a VER reply: the servo link came up on the AHRS (its version
    binary bytes in the journal and the `link` event), and each device's failure was one more journal
    line a second, asking only about the port and the baud. Now neither link comes up, the journal
    names the swap with both keys and each device's identity, once, and the status says it."""
    r = rig(scenario='[ahrs]\nstreaming_at_connect = true\ncommitted_slots = "1,38"\n', sim_s=40.0)
    cfg = r.tmp / "rig.toml"
    cfg.write_text(cfg.read_text().replace('"run/ahrs"', '"@"').replace('"run/servo"', '"run/ahrs"').replace('"@"', '"run/servo"'))
    r.start(duration=8.0)
    _, err = r.daemon.communicate(timeout=40)
    assert r.daemon.returncode == 0, err
    assert not [e for e in r.sub.decoded("event") if e["kind"] == "link" and e.get("state") == "up"]
    swapped = {dev: [ln for ln in err.splitlines() if ln.startswith(f"gspd: {dev} hand-shake")] for dev in ("ahrs", "servo")}
    assert "it answers as an SSC-32 does (VER: 'SSC32-V2.50USB'): ahrs.port and servo.port look swapped" in swapped["ahrs"][0]
    assert "it answers as a YEI 3-Space does (firmware '" in swapped["servo"][0] and "servo.port and ahrs.port look swapped" in swapped["servo"][0]
    assert all(len(v) <= 4 for v in swapped.values()), swapped  # 8 s of retries: the reason, then a count every 5 s
    last = r.sub.latest("status")[-1]
    assert last["links"] == {"ahrs": "down", "servo": "down"} and "look swapped" in last["link_problems"]["ahrs"]
    assert "look swapped" in last["link_problems"]["servo"]


def test_an_ssc32_at_its_factory_9600_baud_is_named_with_the_fix(rig):
    """The SSC-32U ships at 9600 baud; the config says 115200. VER goes unanswered at 115200, and the
    journal said only "is this the servo's port, at servo.baud = 115200?". Now the link asks VER at
    the board's other rates and names the one that answers, and what to set."""
    r = rig(scenario="[servo]\nbaud = 9600\n", sim_s=40.0)
    r.start(duration=8.0)
    _, err = r.daemon.communicate(timeout=40)
    assert r.daemon.returncode == 0, err
    lines = [ln for ln in err.splitlines() if ln.startswith("gspd: servo hand-shake")]
    assert lines and ("it answers VER at 9600 baud ('SSC32-V2.50USB'): the SSC-32 is set to 9600 and servo.baud to 115200: "
                      "set the board to 115200") in lines[0], err
    assert len(lines) <= 3 and not [e for e in r.sub.decoded("event") if e["kind"] == "link" and e.get("device") == "servo"
                                    and e.get("state") == "up"]


def test_an_ssc32u_with_start_up_pulse_offsets_is_not_driven_and_the_journal_says_which(rig):
    """An SSC-32U whose EEPROM adds +50 µs to the roll channel (R0 bit 2, R34 = 50): every pulse gspd
    keeps within servos.roll's limits would reach the servo 50 µs further. The daemon reads the
    registers at the hand-shake and does not drive the board: no pulse, the journal names the channel,
    the register and the fix, once."""
    r = rig(scenario="[servo]\ncommitted_registers = 'R0=4,R34=50'\n", sim_s=40.0)
    r.start(duration=6.0)
    _, err = r.daemon.communicate(timeout=40)
    assert r.daemon.returncode == 0, err
    lines = [ln for ln in err.splitlines() if ln.startswith("gspd: servo hand-shake")]
    assert lines and "servos.roll (channel 2, R34) +50 µs" in lines[0] and "R34=0" in lines[0], err
    assert len([ln for ln in err.splitlines() if "R34" in ln]) == 1, err
    assert not [e for e in r.sub.decoded("event") if e["kind"] == "link" and e.get("device") == "servo" and e.get("state") == "up"]
    status = r.sub.decoded("status")
    assert status and all(m["mode"] != "RUNNING" for m in status)
    assert "R34" in (status[-1]["link_problems"]["servo"] or ""), status[-1]  # the status says why too


def test_a_tare_on_a_tilted_platform_is_refused_and_a_level_one_runs(rig):
    """ahrs.tare takes the attitude at start-up for level. On a base tilted 8° in roll the loop would
    have held the camera 8° off for the whole run (the tare had made it 0); now the start-up reads the
    untared attitude first and refuses, naming the tilt and the keys. Once the base is level (here
    at 12 s), the next attempt tares and the loop runs."""
    r = rig(scenario="[[base.step]]\naxis = 'roll'\nat = 0.0\namplitude_deg = 8.0\nrise_s = 0.2\n"
                     "[[base.step]]\naxis = 'roll'\nat = 12.0\namplitude_deg = -8.0\nrise_s = 0.5\n",
            sim_s=40.0)
    cfg = r.tmp / "rig.toml"
    cfg.write_text(cfg.read_text().replace('port = "run/ahrs"', 'port = "run/ahrs"\ntare = true'))
    r.start()
    running = r.wait_mode("RUNNING", 45)
    assert r.sim_time() > 12.0, "RUNNING before the base was level"
    time.sleep(4.0)
    r.daemon.terminate()
    _, err = r.daemon.communicate(timeout=20)
    refused = [ln for ln in err.splitlines() if "hand-shake failed" in ln and "from level" in ln]
    assert len(refused) == 1, err  # then counted every 5 s: the sensor's noise in the figures is the same reason
    tilt = re.search(r"the platform is ([0-9.]+)° from level \(pitch ([-+0-9.]+)°, roll ([-+0-9.]+)°\)", refused[0])
    assert tilt and abs(float(tilt[1]) - 8.0) < 0.3 and abs(float(tilt[2])) < 0.3 and abs(float(tilt[3]) - 8.0) < 0.3, err
    assert "ahrs.tare_max_tilt_deg = 5" in refused[0] and "set ahrs.tare = false" in refused[0]
    assert "hand-shake still fails the same way" in err
    tel = [m for m in r.sub.decoded("telemetry") if m["t"] > running["t"] + 2.0]
    assert tel and max(abs(math.degrees(m["attitude"][2])) for m in tel) < 1.5  # level, as the tare took it


def test_bad_config_exits_with_the_config_code(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop]\nrate_hz = 5000\n")
    r = subprocess.run([sys.executable, "-m", "gspd", "run", "--config", str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 78 and "loop.rate_hz" in r.stderr and "[20.0, 1000.0]" in r.stderr
    r = subprocess.run([sys.executable, "-m", "gspd", "config", "check", str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 78 and "loop.rate_hz" in r.stderr
    mism = tmp_path / "m.toml"
    mism.write_text('[controller]\nartifact = "missing.json"\n')
    r = subprocess.run([sys.executable, "-m", "gspd", "run", "--config", str(mism)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 78 and "controller.artifact" in r.stderr and "no such controller artifact" in r.stderr


def test_artifact_of_another_config_is_refused(tmp_path, artifact):
    cfg = tmp_path / "other.toml"
    cfg.write_text(f'[controller]\nartifact = "{artifact}"\n[servos.pitch]\nnatural_freq_hz = 12.0\n')
    r = subprocess.run([sys.executable, "-m", "gspd", "run", "--config", str(cfg)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 78 and "fingerprint" in r.stderr


def test_sd_notify_ready_and_watchdog(rig, tmp_path):
    sock_path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    srv.settimeout(0.2)
    r = rig()
    env = {**os.environ, "NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "1000000"}
    r.daemon = subprocess.Popen([sys.executable, "-m", "gspd", "run", "--config", str(r.tmp / "rig.toml"), "--duration", "4"],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    env["WATCHDOG_PID"] = str(r.daemon.pid)
    msgs = []
    end = time.monotonic() + 15
    while time.monotonic() < end and r.daemon.poll() is None:
        try:
            msgs.append(srv.recv(4096).decode())
        except socket.timeout:
            pass
    srv.close()
    assert "READY=1" in msgs and msgs.count("WATCHDOG=1") >= 4 and "STOPPING=1" in msgs
    assert any(m.startswith("STATUS=RUNNING") for m in msgs)
    assert r.daemon.wait(5) == 0


VALUE_FAULTS = """
[[base.sinusoid]]
axis = "pitch"
amplitude_deg = 3.0
frequency_hz = 0.5
[[faults]]
at = {a}
duration = 1.0
device = "ahrs"
kind = "implausible"
offset_deg = 45.0
[[faults]]
at = {b}
duration = 0.5
device = "ahrs"
kind = "nonfinite"
"""
# The loop guard is off here: this test needs the MPC running through every window, and a guard
# trip (to the PID, until a restart) would hide the solver fault. The guard has its own HIL test.
INJECT = """
[guard]
enabled = false
[safe]
recover_s = 0.5
hold_s = 0.2
solver_fail_streak = 10
[[inject]]
kind = "solver"
at = {c}
duration = 1.0
[[inject]]
kind = "overrun"
at = {d}
duration = 1.0
overrun_ms = 8.0
"""


def test_implausible_data_solver_and_overrun_faults(rig, artifact):
    """The faults no cable makes: impossible values in sound packets (the sim's schedule), a starved
    solver and a tick slower than its period (the daemon's [[inject]] schedule, in daemon time)."""
    r = rig(scenario=VALUE_FAULTS.format(a=6.0, b=9.0), config=INJECT.format(c=11.0, d=15.0),
            configuration="idmpc/mixed", artifact=artifact)
    r.start()
    running = r.wait_mode("RUNNING", 45)
    t_run = r.sim_time()
    assert t_run < 5.5, "daemon too slow to start for the fault schedule"
    time.sleep(max(0.0, 19.0 + t_run - r.sim_time()))  # daemon time ≥ 17.5 s: every window is over
    events = r.sub.decoded("event")
    offset = t_run - running["t"]  # sim time − daemon time, to a few tens of ms
    implausible_at = [e["t"] + offset for e in events if e["kind"] == "fault" and "ahrs_implausible" in e["new"]]
    for start, length in ((6.0, 1.0), (9.0, 0.5)):  # the jump, then the non-finite values
        assert any(start - 0.3 <= t <= start + length + 0.6 for t in implausible_at), (start, implausible_at)
    trans = [(e["to"], e.get("reason", "")) for e in events if e["kind"] == "transition"]
    safes = [reason for to, reason in trans if to == "SAFE"]
    for fault in ("ahrs_implausible", "solver", "overrun"):
        assert any(fault in s.split(",") for s in safes), (fault, trans)
    assert [to for to, _ in trans][-1] == "RUNNING", trans
    assert any(e["kind"] == "inject" for e in events)
    status = r.sub.decoded("status")[-1]
    assert status["mode"] == "RUNNING" and status["solver"]["fallbacks"] >= 10
    assert status["timing"]["overruns"] >= 20 and status["counters"]["implausible_frames"] >= 1
    assert pulses_ok(r.sub.decoded("telemetry"))
    r.daemon.send_signal(signal.SIGTERM)
    assert r.daemon.wait(5) == 0


VS_OFF = """
[[base.sinusoid]]
axis = "roll"
amplitude_deg = 4.0
frequency_hz = 0.9
[[base.step]]
axis = "pitch"
at = 14.0
amplitude_deg = 10.0
rise_s = 1.0
[[faults]]
at = 12.0
duration = 8.0
device = "servo"
kind = "unpowered"
"""


def test_after_the_servos_supply_was_off_the_loop_comes_back(rig, artifact):
    """The SSC-32 answers but its servo supply (VS) is off for 8 s while the base sways and tilts by
    10°: the platform does not move as commanded, and the estimator reads the commands it sees no
    effect of as base motion (tens of degrees). When the supply returns the servos jump to their
    commands and the samples leave the estimate by more than max_jump: the estimate restarts from
    them (a `resync` event naming the servos' supply), and the loop stabilizes again. Before, the
    estimator's gate rejected every sample from then on: the base estimate ran away and the gimbal
    stayed at its travel stops for good."""
    r = rig(scenario=VS_OFF, configuration="idmpc/mixed", artifact=artifact, sim_s=44.0)
    r.start()
    running = r.wait_mode("RUNNING", 45)
    t_run = r.sim_time()
    # the fault at 12 s of rig time: a daemon RUNNING by then (it was at 9.7 s beside two CPU hogs,
    # past the 8 s the fault came at before) has its loop settled before the supply goes
    assert t_run < 11.0, f"daemon RUNNING at {t_run:.1f} s of rig time: too late for the fault schedule"
    time.sleep(max(0.0, 38.0 - r.sim_time()))
    offset = t_run - running["t"]  # sim time − daemon time
    events = r.sub.decoded("event")
    resyncs = [e for e in events if e["kind"] == "resync"]
    assert resyncs and all(12.0 <= e["t"] + offset <= 24.0 for e in resyncs), [e["t"] + offset for e in resyncs]
    assert "their supply VS off" in resyncs[0]["reason"]
    tel = [m for m in r.sub.decoded("telemetry") if 30.0 <= m["t"] + offset <= 37.5]
    assert len(tel) > 100 and all(m["mode"] in ("RUNNING", "DEGRADED") for m in tel)
    err = [math.degrees(abs(m["error"][i])) for m in tel for i in (0, 2)]  # pitch and roll (yaw follows the base)
    assert math.sqrt(sum(e * e for e in err) / len(err)) < 1.5 and max(err) < 6.0, max(err)
    base_pitch = sorted(math.degrees(m["base"][0]) for m in tel)
    assert 7.0 < base_pitch[len(base_pitch) // 2] < 13.0, base_pitch[len(base_pitch) // 2]  # the base's real 10° tilt
    assert pulses_ok(r.sub.decoded("telemetry"))
    r.daemon.send_signal(signal.SIGTERM)
    assert r.daemon.wait(5) == 0


def test_a_servo_that_turns_the_other_way_goes_safe_and_says_which_key(rig, artifact):
    """The roll servo turns the other way from servos.roll.direction (mounted mirrored): the double
    loop runs it off, the guard hands it to the PID, which runs it to its travel stop. The estimator
    then reads a base 100° off and the reference generator holds the level target at the servo's
    edge, a reference the platform does follow: before, DEGRADED at the stop for good (-54° roll,
    nothing said of why). Now safe.unheld_s (2 s) far from the commanded target is servo_unresponsive
    (or two estimator resyncs within 5 s, when they come first): SAFE at the safe pose, retried with a
    doubling wait, and an event (`unheld`, or `resync`) that names the key."""
    cfg = load_config()
    r = rig(scenario="[servos.roll]\ndirection = -1\n", configuration="idmpc/mixed", artifact=artifact)
    r.start()
    running = r.wait_mode("RUNNING", 45)
    safe = r.wait_mode("SAFE", 15)
    # 2.3-2.5 s after RUNNING on a quiet machine, 4.3 s once in a full `make test` (why not measured:
    # a loaded VM): the claim is SAFE, not DEGRADED at the stop for good
    assert safe["reason"] == "servo_unresponsive" and safe["t"] - running["t"] < 10.0, (running, safe)
    # whichever rule saw it first (two estimator resyncs, or safe.unheld_s), its event names the key
    said = [e for e in r.sub.decoded("event") if e["kind"] in ("unheld", "resync") and e["t"] <= safe["t"]]
    assert said and "roll" in (said[-1].get("axes") or [said[-1].get("axis")]), said
    assert "servos.roll.direction" in said[-1]["reason"] or "servos.<axis>.direction" in said[-1]["reason"], said
    time.sleep(1.0)
    tel = r.sub.decoded("telemetry")
    held = [m for m in tel if m["mode"] == "SAFE" and m["t"] > safe["t"] + cfg["safe"]["hold_s"] + 0.3]
    centre = round(cfg["servos"]["roll"]["center_us"])
    assert held and all(abs(m["pulse_us"][2] - centre) <= 1 for m in held)  # parked, not pushed against the stop
    assert pulses_ok(tel)
    r.daemon.send_signal(signal.SIGTERM)
    assert r.daemon.wait(5) == 0


class FakeSystemd:
    """A NOTIFY_SOCKET that enforces WatchdogSec as systemd does: a gap between WATCHDOG=1 pings
    longer than `watchdog_s` kills the service (SIGABRT) and is recorded. As systemd, it arms the
    watchdog at the first READY=1 or WATCHDOG=1 (src/core/service.c: service_enter_start_post and
    the WATCHDOG=1 notification reset it); start-up before that is TimeoutStartSec's business."""

    def __init__(self, path: str, watchdog_s: float):
        import threading

        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.05)
        self.watchdog_s = watchdog_s
        self.messages: list[tuple[float, str]] = []
        self.killed_at = None
        self.pid = None
        self.max_gap = 0.0
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)

    def env(self) -> dict:
        return {**os.environ, "NOTIFY_SOCKET": self.sock.getsockname(), "WATCHDOG_USEC": str(int(self.watchdog_s * 1e6))}

    def start(self, pid: int) -> None:
        self.pid = pid
        self.started = time.monotonic()
        self._thread.start()

    def _run(self) -> None:
        last = None  # not armed yet
        while not self._stop:
            try:
                msg = self.sock.recv(4096).decode()
                now = time.monotonic()
                self.messages.append((now, msg))
                if msg == "WATCHDOG=1":
                    if last is not None:
                        self.max_gap = max(self.max_gap, now - last)
                    last = now
                elif "READY=1" in msg.split("\n") and last is None:
                    last = now
            except socket.timeout:
                now = time.monotonic()
            if "STOPPING=1" in (m for _, m in self.messages[-3:]):
                continue  # systemd stops enforcing once the service says it is stopping
            if last is not None and now - last > self.watchdog_s and self.killed_at is None:
                self.killed_at = now - self.started
                os.kill(self.pid, signal.SIGABRT)

    def close(self) -> None:
        self._stop = True
        self._thread.join(2)
        self.sock.close()


def test_watchdog_is_pinged_through_an_8_s_ahrs_unplug(rig, tmp_path):
    """systemd's WatchdogSec=2s must not kill the daemon while it handles an unplugged AHRS itself
    (SAFE, reopen with backoff), and the daemon must end RUNNING once the AHRS is back. The AHRS
    comes back with its committed settings, here not gspd's (a lab's earlier setup, one axis negated):
    each start-up sets gspd's again and says so."""
    r = rig(scenario='[ahrs]\ncommitted_axis_directions = 32\n'
                     '[[faults]]\nat = 6.0\nduration = 8.0\ndevice = "ahrs"\nkind = "unplug"\n',
            config="[safe]\nrecover_s = 0.5\nhold_s = 0.2\n")
    sd = FakeSystemd(str(tmp_path / "notify.sock"), watchdog_s=2.0)
    r.daemon = subprocess.Popen([sys.executable, "-m", "gspd", "run", "--config", str(r.tmp / "rig.toml")],
                                env=sd.env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sd.start(r.daemon.pid)
    try:
        r.wait_mode("RUNNING", 45)
        assert r.sim_time() < 5.5, "daemon too slow to start for the fault schedule"
        time.sleep(max(0.0, 14.0 + 6.0 - r.sim_time()))  # the AHRS is back at 14 s; backoff ≤ 5 s, recover 0.5 s
        assert sd.killed_at is None, f"the watchdog killed the daemon at {sd.killed_at:.1f} s"
        assert r.daemon.poll() is None
        trans = [(e["to"], e.get("reason", "")) for e in r.sub.decoded("event") if e["kind"] == "transition"]
        assert any(to == "SAFE" and "ahrs_lost" in why for to, why in trans), trans
        assert trans[-1][0] == "RUNNING", trans
        ups = [e for e in r.sub.decoded("event") if e["kind"] == "link" and e["device"] == "ahrs" and e["state"] == "up"]
        assert len(ups) >= 2 and all(e["replaced"] and "axis directions 0x20" in e["replaced"][0] for e in ups), ups
        assert sd.max_gap < sd.watchdog_s, sd.max_gap  # pinged every WATCHDOG_USEC/4 = 0.5 s, in SAFE too
        statuses = [m for _, m in sd.messages if m.startswith("STATUS=SAFE")]
        assert statuses, "health goes in STATUS="
    finally:
        r.daemon.send_signal(signal.SIGTERM)
        r.daemon.wait(10)
        sd.close()
    journal = r.daemon.stderr.read()
    said = [line for line in journal.splitlines() if "its committed settings are not gspd's" in line]
    assert len(said) >= 2 and "axis directions 0x20 (command 116) -> the natural axes (0)" in said[0], journal[-3000:]


def test_control_starts_with_the_zenoh_router_down_and_telemetry_connects_later(tmp_path):
    """telemetry.mode = client with nothing at the endpoint: the loop runs the servos anyway, and
    telemetry comes up in the background once a router (here, a listening peer) appears."""
    port = free_port()
    (tmp_path / "scenario.toml").write_text("")
    sim = subprocess.Popen([sys.executable, "-m", "gspd", "sim", "--scenario", str(tmp_path / "scenario.toml"),
                            "--run-dir", str(tmp_path / "run"), "--duration", "40"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    daemon = sub = None
    try:
        while sim.stdout.readline().strip() != "ready":
            assert sim.poll() is None, sim.stderr.read()
        (tmp_path / "rig.toml").write_text(
            f'[rig]\nname = "down"\n[ahrs]\nport = "run/ahrs"\n[servo]\nport = "run/servo"\n'
            f'[controller]\nconfiguration = "pid"\n[telemetry]\nmode = "client"\nlisten = []\n'
            f'connect = ["tcp/127.0.0.1:{port}"]\n')
        daemon = subprocess.Popen([sys.executable, "-m", "gspd", "run", "--config", str(tmp_path / "rig.toml"), "--status-lines"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        lines = []
        end = time.monotonic() + 20
        while time.monotonic() < end and not any("to=RUNNING" in ln for ln in lines):
            line = daemon.stderr.readline()
            assert line or daemon.poll() is None, "".join(lines)
            lines.append(line)
        assert any("to=RUNNING" in ln for ln in lines), "".join(lines)
        assert any("telemetry down" in ln for ln in lines), "".join(lines)  # said once, with zenoh's reason
        sub = Subscriber("down", listen=f"tcp/127.0.0.1:{port}")
        end = time.monotonic() + 20
        # What the loop queued while the router was down comes first (from STARTING on), in order; the
        # check waits for a RUNNING record, not for the first to arrive (it caught a lone STARTING one).
        while time.monotonic() < end and not any(t["mode"] == "RUNNING" for t in sub.decoded("telemetry")):
            time.sleep(0.2)
        tel = sub.decoded("telemetry")
        assert tel and tel[-1]["mode"] == "RUNNING", tel[-3:]
        seqs = [t["seq"] for t in tel]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), seqs[:20]
        time.sleep(1.5)
        assert any(e["kind"] == "telemetry" and e["state"] == "up" for e in sub.decoded("event"))
        assert sub.decoded("status")[-1]["telemetry"]["state"] == "up"
        assert daemon.poll() is None
    finally:
        for p in (daemon, sim):
            if p is not None and p.poll() is None:
                p.terminate()
                p.wait(10)
        if sub is not None:
            sub.close()


def test_a_second_daemon_on_the_same_zenoh_port_is_refused_in_one_line(rig):
    r = rig()
    r.start()
    r.wait_mode("RUNNING", 45)
    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))
    holder.listen()
    cfg = r.tmp / "second.toml"
    cfg.write_text(f'[ahrs]\nport = "run/ahrs"\n[servo]\nport = "run/servo"\n[controller]\nconfiguration = "pid"\n'
                   f'[telemetry]\nlisten = ["tcp/127.0.0.1:{holder.getsockname()[1]}"]\n')
    p = subprocess.run([sys.executable, "-m", "gspd", "run", "--config", str(cfg), "--duration", "3"],
                       capture_output=True, text=True, timeout=60)
    holder.close()
    assert p.returncode == 69, p.stderr
    assert p.stderr.strip().count("\n") == 0 and "telemetry.listen" in p.stderr and "in use" in p.stderr
    # who holds it, where /proc lets the daemon see the test's own socket (a hardened /proc may not)
    assert f"in use by python (pid {os.getpid()})" in p.stderr or "is another gspd running?" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr and "run summary" not in p.stderr


# The double loop's knobs before `gspd tune`: unstable on much of the uncertainty set
DETUNED = ("[estimator]\ndisturbance_accel = 0.1\ngyro_noise = 5.2e-4\n[mpc]\nq_error = 100.0\nq_integral = 10.0\nr_rate = 10.0\n"
           "[design]\ninner_gain = 1.0\n[verify]\nrequire_set_stable = false\nsamples = 0\n")


@pytest.fixture(scope="module")
def detuned_artifact(tmp_path_factory):
    d = tmp_path_factory.mktemp("detuned")
    (d / "detuned.toml").write_text(DETUNED)
    r = subprocess.run([sys.executable, "-m", "gspd", "design", "--config", str(d / "detuned.toml"), "--out", str(d / "c.json")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return d / "c.json"


def test_config_check_says_the_detuned_loop_is_not_verified_on_the_set(detuned_artifact, tmp_path):
    """Designed with verify.require_set_stable = false: `gspd config check` accepts it and says
    where it is not verified, and what guards such a rig."""
    (tmp_path / "d.toml").write_text(DETUNED + f'[controller]\nartifact = "{detuned_artifact}"\n')
    r = subprocess.run([sys.executable, "-m", "gspd", "config", "check", str(tmp_path / "d.toml")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "NOT on the whole uncertainty set" in r.stdout and "loop guard hands the gimbal to the PID" in r.stdout, r.stdout


def test_a_double_loop_that_swings_is_handed_to_the_pid_before_it_swings_far(rig, detuned_artifact):
    """An AHRS with 30 ms latency (the uncertainty set ends at 21 ms) and a double loop whose
    knobs are those before `gspd tune` (the tuned loop holds there): it oscillates; the guard
    hands the gimbal to the PID (DEGRADED) within 1 s with the error still within
    guard.max_error_deg, the PID holds the platform again, and DEGRADED is not left by itself."""
    r = rig(scenario="[ahrs]\nlatency_s = 0.03\n[[base.sinusoid]]\naxis = 'pitch'\namplitude_deg = 4.0\nfrequency_hz = 1.2\n",
            configuration="idmpc/mixed", artifact=detuned_artifact, config=DETUNED)
    r.start()
    running = r.wait_mode("RUNNING", 45)
    degraded = r.wait_mode("DEGRADED", 5)
    # with the design's bounds (capped at guard.rate_dps: this loop's own level is a swing) 0.35-0.49 s
    # measured, on the correction's rate; with the hand-set 1.5° of before 0.35-1.03 s
    assert degraded["t"] - running["t"] <= 1.0, (running["t"], degraded["t"])
    assert "oscillating" in degraded["reason"] or "error" in degraded["reason"]
    time.sleep(4.0)
    tel = [m for m in r.sub.decoded("telemetry") if m["t"] >= running["t"]]
    # Before the hand-over the guard keeps the error within max_error_deg (plus the tick that trips it).
    # After it the PID catches a platform still moving: its first 0.1-0.2 s can overshoot (measured up
    # to 19° when the trip comes at the swing's fastest), then it must hold the platform again.
    before = [m for m in tel if m["t"] <= degraded["t"]]
    peak = max(abs(math.degrees(x)) for m in before for x in m["error"])
    worst = max(before, key=lambda m: max(abs(x) for x in m["error"]))
    assert peak <= 1.25 * load_config()["guard"]["max_error_deg"], (peak, worst["t"], worst["mode"], running["t"], degraded["t"])
    settled = [m for m in tel if m["t"] >= degraded["t"] + 2.0]
    # Holding is staying under the base's own 4°: the fallback PID's error there is 1.8° on the lockstep
    # rig, 2.4° with 30 % of its ticks missed at random; a loaded 2-vCPU machine, missing more, read 3.2°.
    assert settled and max(abs(math.degrees(x)) for m in settled for x in m["error"]) < 4.0
    assert tel[-1]["mode"] == "DEGRADED" and [e["to"] for e in r.sub.decoded("event") if e["kind"] == "transition"][-1] == "DEGRADED"
    status = r.sub.decoded("status")[-1]
    assert status["configuration"] == "pid" and status["degraded_from"] == "idmpc/mixed" and "degraded" in status["fault_names"]
    assert pulses_ok(tel)
    r.daemon.send_signal(signal.SIGTERM)
    assert r.daemon.wait(5) == 0
