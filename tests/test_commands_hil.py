"""HIL: the real daemon on the virtual rig, pointed over zenoh (gspd cmd's code path), secured by
zenoh's authentication and access control, refusing bad input and floods."""

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gspd import cmd
from gspd.telemetry import Subscriber, zenoh_config
from test_hil import DETUNED, detuned_artifact, free_port, pulses_ok, unless_starved  # noqa: F401 - the fixture

pytestmark = pytest.mark.hil

PAN = "[[base.step]]\naxis = 'yaw'\nat = 12.0\namplitude_deg = 20.0\nrise_s = 2.0\n"


class CmdRig:
    """`gspd sim` and `gspd run` with commands on; the daemon listens where clients command it."""

    def __init__(self, tmp: Path, commands: str = "", scenario: str = PAN, configuration: str = "pid", extra: str = "",
                 artifact: Path | None = None, telemetry: str = "", proto: str = "tcp"):
        self.tmp, self.port = tmp, free_port()
        self.ep = f"{proto}/localhost:{self.port}" if proto == "tls" else f"{proto}/127.0.0.1:{self.port}"
        (tmp / "sc.toml").write_text(scenario)
        self.sim = subprocess.Popen([sys.executable, "-m", "gspd", "sim", "--scenario", str(tmp / "sc.toml"), "--run-dir",
                                     str(tmp / "run"), "--duration", "90"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        while self.sim.stdout.readline().strip() != "ready":
            assert self.sim.poll() is None, self.sim.stderr.read()
        self.t0 = time.monotonic()
        (tmp / "rig.toml").write_text(
            f'[rig]\nname = "cmd"\n[ahrs]\nport = "run/ahrs"\n[servo]\nport = "run/servo"\n'
            f'[controller]\nconfiguration = "{configuration}"\n' + (f'artifact = "{artifact}"\n' if artifact else "") +
            f'[telemetry]\nlisten = "{self.ep}"\n{telemetry}[commands]\nenabled = true\n{commands}{extra}')
        self.daemon = subprocess.Popen([sys.executable, "-m", "gspd", "run", "--config", str(tmp / "rig.toml")],
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(1.0)
        self.sub = Subscriber("cmd", connect=self.ep)

    def sim_time(self) -> float:
        return time.monotonic() - self.t0

    def last(self) -> dict:
        tel = self.sub.latest("telemetry")  # not the whole run, decoded 20 times a second beside the rig
        return tel[-1] if tel else {}

    def wait(self, pred, timeout: float, what: str) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            t = self.last()
            if t and pred(t):
                return t
            assert self.daemon.poll() is None, self.daemon.stderr.read()
            time.sleep(0.05)
        raise AssertionError(f"{what}: not within {timeout} s; last telemetry {self.last()}")

    def close(self) -> None:
        for p in (self.daemon, self.sim):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
        self.sub.close()


def deg(t: dict, key: str, i: int) -> float:
    return math.degrees(t[key][i])


def transitions(r: CmdRig) -> list[tuple[str, str]]:
    return [(e["from"], e["to"]) for e in r.sub.decoded("event") if e["kind"] == "transition"]


def wait_for(pred, timeout: float, what: str, r: CmdRig) -> None:
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, f"{what}: not within {timeout} s; transitions {transitions(r)}"
        assert r.daemon.poll() is None, r.daemon.stderr.read()
        time.sleep(0.05)


def send(r: CmdRig, verb: str, body) -> dict | None:
    return cmd.send("cmd", r.ep, verb, body if isinstance(body, bytes) else json.dumps(body).encode(), 2.0)


@pytest.fixture
def rig(tmp_path):
    r = CmdRig(tmp_path)
    yield r
    r.close()


def test_point_follow_and_neutral_through_commands(rig):
    r = rig
    r.wait(lambda t: t["mode"] == "RUNNING", 20, "RUNNING")
    assert send(r, "attitude", {"pitch": -20})["result"] == "accepted"
    t = r.wait(lambda t: abs(deg(t, "attitude", 0) + 20) < 1.0, 5, "pitch at -20°")
    assert t["axis_modes"] == ["lock", "follow", "lock"] and deg(t, "target", 0) == pytest.approx(-20, abs=1e-6)
    assert send(r, "follow", {"axis": "yaw", "deadband_deg": 5, "speed_dps": 30})["result"] == "accepted"
    while r.sim_time() < 16.5:  # the base pans 20° in yaw from 12 s to 14 s
        time.sleep(0.1)
    # The follow centre tracks the estimator's base (through the follow filter), which overshoots the
    # pan's end by up to 1.4° and returns over 2 s (the tuned estimator is slow on the base's
    # acceleration, docs/control.md); the dead band then keeps the centre where the overshoot put
    # it: 15° to 16.4°, and once 17.1° (a full `make test` on a loaded machine: the real daemon's
    # missed ticks move the estimate's overshoot).
    t = r.wait(lambda t: -0.5 < deg(t, "reference", 1) - 15 < 2.5 and -1.5 < deg(t, "attitude", 1) - 15 < 2.5, 5,
               "yaw follows the 20° pan less the 5° dead band")
    assert t["axis_modes"][1] == "follow"
    assert send(r, "attitude", {"yaw": 30, "yaw_frame": "earth"})["result"] == "accepted"
    t = r.wait(lambda t: abs(deg(t, "attitude", 1) - 30) < 1.5, 5, "yaw locked at 30°")
    assert t["axis_modes"][1] == "lock"
    assert send(r, "neutral", {})["result"] == "accepted"
    r.wait(lambda t: abs(deg(t, "attitude", 0)) < 1.0 and abs(deg(t, "attitude", 1) - 20) < 1.5, 5,
           "neutral: level, yaw with the vehicle (20°)")
    ev = [e for e in r.sub.decoded("event") if e["kind"] == "command"]
    assert [e["verb"] for e in ev] == ["attitude", "follow", "attitude", "neutral"]
    assert not [e for e in r.sub.decoded("event") if e["kind"] == "heading"]  # a true compass: its heading is the gyro's
    assert pulses_ok(r.sub.decoded("telemetry"))


def test_a_yaw_lock_on_a_compass_the_yaw_servos_magnet_pulls_is_named(tmp_path):
    """The camera locked on an earth heading while the vehicle yaws ±25° at 0.1 Hz, so the yaw servo
    turns it back past a magnet on the base that pulls the heading by 10°·sin(servo): the loop holds
    the heading it reads, the camera swings by degrees, and nothing else says so. The daemon does,
    within a swing: its heading moved beyond its gyro (a `heading` event naming ahrs.compass = false)."""
    r = CmdRig(tmp_path, scenario="[ahrs]\nmagnetic_yaw_error_deg = 10.0\n"
                                   "[[base.sinusoid]]\naxis = 'yaw'\namplitude_deg = 25.0\nfrequency_hz = 0.1\n")
    try:
        r.wait(lambda t: t["mode"] == "RUNNING", 20, "RUNNING")
        assert send(r, "attitude", {"yaw": 0, "yaw_frame": "earth"})["result"] == "accepted"
        locked = r.wait(lambda t: t["axis_modes"][1] == "lock", 5, "yaw locked")
        wait_for(lambda: [e for e in r.sub.decoded("event") if e["kind"] == "heading"], 15, "a heading event", r)
        told = [e for e in r.sub.decoded("event") if e["kind"] == "heading"]
        assert len(told) == 1 and told[0]["t"] > locked["t"] - 1.0, told
        assert abs(told[0]["heading_less_gyro_deg"]) > 2.0 and told[0]["yaw_servo_turn_deg"] >= 5.0, told
        assert "ahrs.compass = false" in told[0]["advice"]
    finally:
        r.close()


def test_a_target_past_the_servo_reach_is_held_at_its_edge_and_the_reply_says_why(rig):
    """commands.pitch_limit_deg is 60°; the pitch servo's 900–2100 µs turn it ±54°: a 58° target
    stops at the edge (not in a saturated servo with a 4° error the loop winds up on)."""
    r = rig
    r.wait(lambda t: t["mode"] == "RUNNING", 20, "RUNNING")
    reply = send(r, "attitude", {"pitch": 58})
    assert reply["result"] == "accepted" and "servo's reach of ±54.0°" in reply["reason"] and "servos.pitch" in reply["reason"], reply
    t = r.wait(lambda t: abs(deg(t, "attitude", 0) - 54) < 1.5, 6, "pitch at the servo's edge")
    # the edge is the servo's reach from the base, and moves with it (the estimator's base, in the telemetry)
    assert abs(deg(t, "target", 0) - (54.0 + deg(t, "base", 0))) < 0.3 and 52.0 < deg(t, "target", 0) < 56.0, t
    reply = send(r, "attitude", {"pitch": 75})
    assert reply["result"] == "accepted" and "commands.pitch_limit_deg" in reply["reason"], reply
    assert pulses_ok(r.sub.decoded("telemetry"))


def test_a_rig_facing_south_points_its_camera_by_heading(tmp_path):
    """An untared YEI reads its heading: this rig faces south (180°). A yaw lock at heading 200° (20°
    right of the nose) is taken as it is; before, yaw's 90° limit was an earth-frame one and the lock
    went to ±90° and then to the servo's reach edge, 54° off the nose. North, behind the vehicle, is
    past the 90° pan from the nose, and the reply says so."""
    r = CmdRig(tmp_path, scenario="[ahrs]\nheading_deg = 180.0\n")
    try:
        r.wait(lambda t: t["mode"] == "RUNNING", 20, "RUNNING")
        rep = send(r, "attitude", {"yaw": -160, "yaw_frame": "earth"})
        assert rep["result"] == "accepted" and "clamped" not in rep["reason"], rep
        heading = lambda t: (deg(t, "attitude", 1) + 180.0) % 360.0 - 180.0  # noqa: E731
        r.wait(lambda t: abs(heading(t) + 160.0) < 1.5, 6, "yaw at heading 200°")
        rep = send(r, "attitude", {"yaw": 0, "yaw_frame": "earth"})
        assert rep["result"] == "accepted" and "yaw to ±90.0° from the vehicle (commands.yaw_limit_deg)" in rep["reason"], rep
        assert pulses_ok(r.sub.decoded("telemetry"))
    finally:
        r.close()


def test_bad_commands_and_a_flood_are_denied_and_cost_the_loop_nothing(rig):
    r = rig
    r.wait(lambda t: t["mode"] == "RUNNING", 20, "RUNNING")
    for verb, body, result in (("attitude", b"{pitch: ", "denied"), ("attitude", b'{"pitch": NaN}', "denied"),
                               ("attitude", b'{"pitch": 1e9}', "denied"), ("launch", b"{}", "unsupported"),
                               ("attitude", b"{" + b" " * 1_000_000 + b"}", "denied"), ("tare", b"{}", "unsupported")):
        rep = send(r, verb, body)
        assert rep["result"] == result and rep["reason"], (verb, rep)
    # 1 kHz for 1 s from one session: the rate limiter answers, the loop keeps its rate
    n_tel = len(r.sub.decoded("telemetry"))
    import zenoh

    with zenoh.open(zenoh_config({"mode": "peer", "listen": "", "connect": r.ep, "multicast_scouting": False})) as s:
        handlers, t0 = [], time.monotonic()
        for k in range(1000):
            while time.monotonic() < t0 + k / 1000:
                pass
            handlers.append(s.get("gspd/cmd/cmd/rate", payload=b'{"pitch": 1.0}', timeout=3.0))
        results = [json.loads(x.ok.payload.to_bytes())["result"] for h in handlers for x in h if x.ok is not None]
        elapsed = time.monotonic() - t0
    assert len(results) == 1000
    assert 20 <= results.count("accepted") <= 20 + 20 * elapsed + 5 and results.count("denied") == 1000 - results.count("accepted")
    tel = r.sub.decoded("telemetry")[n_tel:]
    assert len(tel) > 50 and all(t["mode"] == "RUNNING" for t in tel) and pulses_ok(tel)  # 200 a second while it lasted
    # The loop's timing under the flood is a figure, not a test (it depends on the machine: a clean-clone
    # CI run on a loaded 2-vCPU VM read a 10.9 ms p99 here): bench/bench_commands.py measures it, flood
    # against no flood. What the test holds is that the loop never left RUNNING and every pulse stayed in range.


def test_commands_need_authentication_and_the_acl(tmp_path, monkeypatch):
    creds = tmp_path / "creds.txt"
    creds.write_text("gspd:daemon-pw\noperator:op-pw\nviewer:view-pw\n")
    monkeypatch.setenv("GSPD_ZENOH_USER", "viewer")
    monkeypatch.setenv("GSPD_ZENOH_PASSWORD", "view-pw")
    r = CmdRig(tmp_path, commands=f'credentials_file = "{creds}"\nusers = ["operator"]\n')
    try:
        r.wait(lambda t: t["mode"] == "RUNNING", 20, "RUNNING: the viewer reads the telemetry")
        time.sleep(0.5)
        pitch_pulse = r.last()["pulse_us"][0]
        assert send(r, "attitude", {"pitch": -25}) is None  # the viewer: dropped by the ACL, no reply
        monkeypatch.delenv("GSPD_ZENOH_USER")
        assert send(r, "attitude", {"pitch": -25}) is None  # no credentials: no link at all
        monkeypatch.setenv("GSPD_ZENOH_USER", "operator")
        monkeypatch.setenv("GSPD_ZENOH_PASSWORD", "wrong")
        assert send(r, "attitude", {"pitch": -25}) is None  # a wrong password: no link
        time.sleep(0.5)
        assert abs(r.last()["pulse_us"][0] - pitch_pulse) <= 20  # nothing moved (a -25° target is ≈ 280 µs)
        assert not [e for e in r.sub.decoded("event") if e["kind"] == "command"]
        # zenoh told the application nothing, but logged each refusal: the daemon's events carry them
        wanted = {("access control", "not allowed to query (ingress)", "viewer", "gspd/cmd/cmd/attitude"),
                  ("authentication", "no credentials", None, None), ("authentication", "wrong password", None, None)}
        end = time.monotonic() + 10
        while time.monotonic() < end:
            refused = [e for e in r.sub.decoded("event") if e["kind"] == "refused"]
            if wanted <= {(e["by"], e["reason"], e["user"], e["key"]) for e in refused}:
                break
            time.sleep(0.1)
        assert wanted <= {(e["by"], e["reason"], e["user"], e["key"]) for e in refused}, refused
        assert all(e["count"] >= 1 for e in refused)
        assert {e["key"] for e in refused if e["by"] == "access control"} == {"gspd/cmd/cmd/attitude"}, refused
        monkeypatch.setenv("GSPD_ZENOH_PASSWORD", "op-pw")
        assert send(r, "attitude", {"pitch": -25})["result"] == "accepted"
        r.wait(lambda t: abs(deg(t, "attitude", 0) + 25) < 1.0, 5, "the operator points the camera")
        assert abs(r.last()["pulse_us"][0] - pitch_pulse) > 100
    finally:
        r.close()


def test_gspd_cmd_cli_prints_the_reply_and_exits_by_result(rig):
    r = rig
    r.wait(lambda t: t["mode"] == "RUNNING", 20, "RUNNING")
    ok = subprocess.run([sys.executable, "-m", "gspd", "cmd", "--config", str(r.tmp / "rig.toml"), "point", "--pitch", "-10"],
                        capture_output=True, text=True, timeout=30)
    assert ok.returncode == 0 and ok.stdout.startswith("accepted: attitude"), ok.stderr
    bad = subprocess.run([sys.executable, "-m", "gspd", "cmd", "--config", str(r.tmp / "rig.toml"), "configuration", "mpc/mixed"],
                         capture_output=True, text=True, timeout=30)
    assert bad.returncode == 70 and "needs a mixed artifact" in bad.stdout
    assert send(r, "configuration", {"name": "nlpid"})["result"] == "accepted"  # bumpless, between prebuilt pipelines
    time.sleep(2.2)
    assert r.sub.decoded("status")[-1]["configuration"] == "nlpid" and r.last()["mode"] == "RUNNING"
    r.wait(lambda t: abs(deg(t, "attitude", 0) + 10) < 1.0, 3, "the NLPID holds the -10° target")
    mon = subprocess.run([sys.executable, "-m", "gspd", "monitor", "--config", str(r.tmp / "rig.toml"), "--duration", "1.5"],
                         capture_output=True, text=True, timeout=30)
    assert "mode" in mon.stdout and " lock " in mon.stdout and "target" in mon.stdout



SLOW_SERVOS = "".join(f"[servos.{a}]\nnatural_freq_hz = 4.95\ndamping = 1.0\n" for a in ("pitch", "yaw", "roll"))


@pytest.fixture(scope="module")
def mixed_artifact(designed_by_cli):
    return designed_by_cli  # tests/conftest.py


def test_pointing_a_double_loop_on_slow_servos_is_no_swing(tmp_path, mixed_artifact):
    """The set's slow servos (0.55× the config's 9 Hz, ζ 1.0) under a pitch sway, ID-MPC/H2-H∞ pointed
    through ±45° by the reference generator (90 °/s, 400 °/s²): the loop reaches every target and
    stays RUNNING, the status names the axes whose correction rate the guard judges on its move
    bound while they move, and none once they have settled. (That the held bounds alone would trip
    is test_loopguard's, with a quicker generator on the lockstep rig: here, at 150 °/s and
    1000 °/s², the real daemon's band-passed pitch error touched its held bound, 2.36° against
    2.35°, in 1 of 8 runs; the error's bound does not move.)"""
    r = CmdRig(tmp_path, scenario=SLOW_SERVOS + "[[base.sinusoid]]\naxis = 'pitch'\namplitude_deg = 4.0\nfrequency_hz = 1.2\n",
               configuration="idmpc/mixed", artifact=mixed_artifact)
    try:
        r.wait(lambda t: t["mode"] == "RUNNING", 20, "RUNNING")
        with unless_starved(r.sub):  # a loop performance in wall time
            for pitch, yaw in ((45, 0), (-45, 0), (-45, 45), (0, 0)):
                assert send(r, "attitude", {"pitch": pitch, "yaw": yaw, "yaw_frame": "earth"})["result"] == "accepted"
                r.wait(lambda t, p=pitch, y=yaw: abs(deg(t, "attitude", 0) - p) < 1.5 and abs(deg(t, "attitude", 1) - y) < 1.5, 5,
                       f"pitch {pitch}°, yaw {yaw}°")
            time.sleep(5.0)  # past the moves' settle time (2.25 s with the defaults) and a 1 Hz status after it
            tel = r.sub.decoded("telemetry")
            assert {t["mode"] for t in tel if t["t"] > tel[0]["t"] + 1.0} == {"RUNNING"}, (
                [e.get("reason") for e in r.sub.decoded("event") if e["kind"] == "transition"], r.sub.latest("status")[-1]["timing"])
            moving = [st["guard"]["moving"] for st in r.sub.decoded("status") if st.get("guard")]
            assert any(m[0] for m in moving) and any(m[1] for m in moving) and not any(moving[-1]), moving
    finally:
        try:
            assert pulses_ok(r.sub.decoded("telemetry"))  # on a machine of any speed, a skip included
        finally:
            r.close()


def test_reset_out_of_degraded(tmp_path, detuned_artifact):  # noqa: F811 - the fixture imported from test_hil
    """A double loop that swings (30 ms AHRS latency, the knobs before gspd tune) is handed to the PID
    (DEGRADED); `reset` gives it back and the re-armed guard takes it away again."""
    r = CmdRig(tmp_path, scenario="[ahrs]\nlatency_s = 0.03\n[[base.sinusoid]]\naxis = 'pitch'\namplitude_deg = 4.0\n"
               "frequency_hz = 1.2\n", configuration="idmpc/mixed", extra=DETUNED, artifact=detuned_artifact)
    try:
        r.wait(lambda t: t["mode"] == "DEGRADED", 25, "the guard hands the swinging loop to the PID")
        assert send(r, "configuration", {"name": "mpc/mixed"})["result"] == "denied"  # reset first
        before = len(transitions(r))
        rep = send(r, "reset", {})
        assert rep["result"] == "accepted" and "idmpc/mixed" in rep["reason"]
        # judged on the events, not on the newest frame: the re-armed guard may trip again within one poll
        wait_for(lambda: ("DEGRADED", "RUNNING") in transitions(r)[before:], 5, "RUNNING again", r)
        wait_for(lambda: ("RUNNING", "DEGRADED") in transitions(r)[before:], 10, "the re-armed guard trips again", r)
        assert send(r, "configuration", {"name": "mpc/hinf"})["result"] == "failed"  # a mixed artifact is loaded
        tel = r.sub.decoded("telemetry")
        assert pulses_ok(tel)
    finally:
        r.close()


def _pki(d: Path, names: tuple[str, ...]) -> None:
    """A lab CA and certificates it signs (CN = name, for localhost), and a stranger's CA and one
    certificate it signs: openssl, as a lab would make them (docs/telemetry.md)."""
    def run(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True)

    for ca in ("ca", "other-ca"):
        run("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", str(d / f"{ca}.key"),
            "-out", str(d / f"{ca}.pem"), "-days", "2", "-subj", f"/CN={ca}")
    (d / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for name, ca in [(n, "ca") for n in names] + [("stranger", "other-ca")]:
        run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", str(d / f"{name}.key"),
            "-out", str(d / f"{name}.csr"), "-subj", f"/CN={name}")
        run("x509", "-req", "-in", str(d / f"{name}.csr"), "-CA", str(d / f"{ca}.pem"), "-CAkey", str(d / f"{ca}.key"),
            "-CAcreateserial", "-out", str(d / f"{name}.pem"), "-days", "2", "-extfile", str(d / "san.ext"))


def test_commands_over_tls_need_a_client_certificate_the_lab_ca_signed(tmp_path, monkeypatch):
    """telemetry.tls_*: mutual TLS on a tls/ endpoint. A tool with the lab CA's certificate commands;
    one with a certificate another CA signed, or with none, gets no link, no reply, no effect."""
    pytest.importorskip("zenoh")
    if subprocess.run(["openssl", "version"], capture_output=True).returncode != 0:
        pytest.skip("openssl is not installed")
    _pki(tmp_path, ("daemon", "operator"))
    tls = "".join(f'tls_{k}_file = "{tmp_path / f}"\n' for k, f in (("ca", "ca.pem"), ("cert", "daemon.pem"), ("key", "daemon.key")))

    def client(cert: str | None, ca: str = "ca") -> None:
        for var in ("GSPD_ZENOH_TLS_CA", "GSPD_ZENOH_TLS_CERT", "GSPD_ZENOH_TLS_KEY"):
            monkeypatch.delenv(var, raising=False)
        if cert:
            monkeypatch.setenv("GSPD_ZENOH_TLS_CA", str(tmp_path / f"{ca}.pem"))
            monkeypatch.setenv("GSPD_ZENOH_TLS_CERT", str(tmp_path / f"{cert}.pem"))
            monkeypatch.setenv("GSPD_ZENOH_TLS_KEY", str(tmp_path / f"{cert}.key"))

    client("operator")  # the fixture's telemetry subscriber is a tool like any other
    r = CmdRig(tmp_path, telemetry=tls, proto="tls")
    try:
        r.wait(lambda t: t["mode"] == "RUNNING", 20, "RUNNING, read over TLS")
        pitch_pulse = r.last()["pulse_us"][0]
        # a stranger's certificate (another CA signed it) with either CA trusted, then no certificate at all
        for who, ca in (("stranger", "other-ca"), ("stranger", "ca"), (None, "ca")):
            client(who, ca)
            try:
                assert send(r, "attitude", {"pitch": -25}) is None, who
            except Exception as exc:  # noqa: BLE001 - zenoh cannot build the link: the session does not open
                assert "TLS" in str(exc) or "Unable to connect" in str(exc), (who, ca, exc)
        p = subprocess.run([sys.executable, "-m", "gspd", "cmd", "--config", str(r.tmp / "rig.toml"), "point", "--pitch", "-25"],
                           capture_output=True, text=True, timeout=30)
        assert p.returncode == 69 and "GSPD_ZENOH_TLS_CA" in p.stderr and "Traceback" not in p.stderr, p.stderr
        time.sleep(0.5)
        assert abs(r.last()["pulse_us"][0] - pitch_pulse) <= 20
        # the daemon refused the stranger's certificate, and the stranger its: both are events
        wanted = {"a certificate the lab's CA did not sign (UnknownIssuer)", "the peer does not trust this daemon's certificate (UnknownCA)"}
        end = time.monotonic() + 10
        while not wanted <= {e["reason"] for e in r.sub.decoded("event") if e["kind"] == "refused" and e["by"] == "tls"}:
            assert time.monotonic() < end, [e for e in r.sub.decoded("event") if e["kind"] == "refused"]
            time.sleep(0.1)
        client("operator")
        assert send(r, "attitude", {"pitch": -25})["result"] == "accepted"
        r.wait(lambda t: abs(deg(t, "attitude", 0) + 25) < 1.0, 5, "the operator points the camera over TLS")
    finally:
        r.close()


def test_a_pointing_move_is_not_read_as_base_motion_let_through(tmp_path):
    """The status's stabilization ratio is the platform's error from its reference ÷ the base's motion:
    a 20° pitch command under a 1 Hz pitch sway stays a fraction of the sway through the second of
    the move. Taken on the platform's attitude (before), that second read 660 %."""
    r = CmdRig(tmp_path, scenario="[[base.sinusoid]]\naxis = 'pitch'\namplitude_deg = 2.0\nfrequency_hz = 1.0\n")
    try:
        r.wait(lambda t: t["mode"] == "RUNNING", 20, "RUNNING")
        time.sleep(2.5)  # a full second of sway in the window
        assert send(r, "attitude", {"pitch": -20})["result"] == "accepted"
        t_cmd = r.last()["t"]
        with unless_starved(r.sub):  # a loop performance in wall time
            r.wait(lambda t: abs(deg(t, "attitude", 0) + 20) < 1.0, 5, "pitch at -20°")
            time.sleep(2.5)
            st = [s for s in r.sub.decoded("status") if s["mode"] == "RUNNING" and s.get("stabilization")]
            during = [s["stabilization"]["pitch"] for s in st if t_cmd <= s["t"] <= t_cmd + 3.0]
            assert len(during) >= 2 and all(x is not None and x < 1.5 for x in during), (during, st[-1]["timing"] if st else None)
    finally:
        r.close()
