"""The base's sway found in a recording (gspd.sway, and `gspd report`'s section on it)."""

import math
import time

import numpy as np
import pytest

from gspd.sway import line

DT = 0.02  # telemetry at 50 Hz (decimation 4)


VIB = math.radians(0.4)


def vibration(rng, n, std=VIB):
    """Broadband base vibration: white noise low-passed at ≈ 8 Hz, as the scenarios' base.noise."""
    x = np.convolve(rng.standard_normal(n), np.ones(3) / 3, mode="same")
    return std * x / x.std()


@pytest.mark.parametrize("f, seconds", [(0.8, 20.0), (1.2, 20.0), (0.35, 30.0), (2.6, 12.0)])
def test_a_sway_in_vibration_is_found_to_a_fraction_of_the_resolution(f, seconds):
    rng = np.random.default_rng(int(f * 100))
    t = np.arange(0.0, seconds, DT)
    amp = math.radians(4.0)
    x = amp * np.sin(2 * math.pi * f * t + 0.7) + vibration(rng, len(t)) + 0.002 * t  # and a slow drift
    s = line(t, x)
    assert s.dominant and s.share > 0.8
    assert abs(s.frequency_hz - f) < 0.1 * s.resolution_hz, (s.frequency_hz, f)
    assert s.amplitude == pytest.approx(amp, rel=0.05)


def test_broadband_motion_has_no_sway():
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 30.0, DT)
    assert not line(t, vibration(rng, len(t), math.radians(2.0))).dominant
    walk = np.cumsum(rng.standard_normal(len(t))) * 1e-3  # a random walk: all of it slow, no line
    assert not line(t, walk).dominant


def test_a_turn_is_no_sway_and_a_slow_line_still_is():
    """A turn of the vehicle (15° in 2 s, 10 s into 30 s, with a tremor): the band's strongest bin
    is its 0.2 Hz edge on the turn's 1/f skirt, with 65 % of the band's power and 1° "amplitude",
    and no line (the demo walker's turn, seen by the daemon, read so before the rule); a true
    sway just above the edge is one."""
    rng = np.random.default_rng(7)
    t = np.arange(0.0, 30.0, DT)
    turn = math.radians(15.0) * np.clip((t - 10.0) / 2.0, 0.0, 1.0) + vibration(rng, len(t), math.radians(0.2))
    s = line(t, turn)
    assert s.share >= 0.5 and s.amplitude >= math.radians(0.5), s  # what share and amplitude alone would call a sway
    assert not s.peak and not s.dominant and s.frequency_hz < 0.21, s
    slow = math.radians(3.0) * np.sin(2 * math.pi * 0.25 * t) + vibration(rng, len(t), math.radians(0.5))
    s = line(t, slow)
    assert s.peak and s.dominant and s.frequency_hz == pytest.approx(0.25, abs=0.005), s


def test_missed_ticks_do_not_move_the_line():
    t = np.arange(0.0, 20.0, DT)
    keep = np.random.default_rng(2).random(len(t)) > 0.2  # a fifth of the telemetry lost
    x = math.radians(3.0) * np.sin(2 * math.pi * 0.9 * t)
    assert line(t[keep], x[keep]).frequency_hz == pytest.approx(0.9, abs=0.005)


def test_a_short_recording_says_so():
    t = np.arange(0.0, 6.0, DT)
    with pytest.raises(ValueError, match="6.0 s of base motion: a sway needs at least 10 s"):
        line(t, np.sin(t))


@pytest.mark.cli
def test_report_names_the_sway_and_the_config_lines(tmp_path):
    """A recording whose base sways at 0.8 Hz on roll and only vibrates on pitch: `gspd report` finds
    the line, says roll sways and pitch and yaw do not, and prints the config line for roll."""
    import json
    import subprocess
    import sys

    from mcap.writer import Writer

    rng = np.random.default_rng(1)
    t = np.arange(0.0, 30.0, DT)
    base = np.zeros((len(t), 3))
    base[:, 0] = vibration(rng, len(t))
    base[:, 2] = math.radians(5.0) * np.sin(2 * math.pi * 0.8 * t + 0.4)
    command = -0.8 * base  # the servos take most of the base out
    path = tmp_path / "sway.mcap"
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        ch = w.register_channel("gspd/lab/telemetry", "json", w.register_schema("gspd.telemetry", "jsonschema", b"{}"))
        for k, tk in enumerate(t):
            att = base[k] + command[k]
            msg = {"t": tk, "seq": 4 * k, "mode": "RUNNING", "faults": 0, "attitude": att.tolist(), "rate": [0.0] * 3,
                   "reference": [0.0] * 3, "error": att.tolist(), "base": base[k].tolist(), "command": command[k].tolist(),
                   "pulse_us": [1500] * 3, "tick": {"compute_us": 300, "jitter_us": 20}}
            w.add_message(ch, log_time=int(tk * 1e9) + 1, data=json.dumps(msg).encode(), publish_time=int(tk * 1e9) + 1)
        w.finish()
    r = subprocess.run([sys.executable, "-m", "gspd", "report", str(path), "--out", str(tmp_path / "rep")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    sway = json.loads((tmp_path / "rep" / "summary.json").read_text())["sway"]
    assert sway["roll"]["dominant"] and sway["roll"]["frequency_hz"] == pytest.approx(0.8, abs=0.005)
    assert sway["roll"]["amplitude_deg"] == pytest.approx(5.0, rel=0.05)
    assert not sway["pitch"]["dominant"] and not sway["yaw"]["dominant"]
    md = (tmp_path / "rep" / "summary.md").read_text()
    assert "sway_roll_hz = 0.800" in md and "sway_pitch_hz" not in md


@pytest.mark.cli
@pytest.mark.design
def test_design_verifies_the_sway_model_over_the_set(tmp_path):
    """`gspd design` closes the whole loop with the sway's model: the compare scenario's sway holds
    on the set; a fast sway followed fast does not, and the refusal names the knob."""
    import subprocess
    import sys

    def design(toml: str):
        cfg = tmp_path / "gspd.toml"
        cfg.write_text(toml)
        return subprocess.run([sys.executable, "-m", "gspd", "design", "--config", str(cfg), "--out", str(tmp_path / "c.json")],
                              capture_output=True, text=True, timeout=300)

    ok = design("[estimator]\nsway_pitch_hz = 1.2\nsway_roll_hz = 0.8\n")
    assert ok.returncode == 0, ok.stderr
    assert "with the base's sway modelled (pitch 1.2 Hz, roll 0.8 Hz)" in ok.stderr
    assert ok.stdout.count("8/8 vertices and 50/50 sampled rigs stable") == 3
    bad = design("[estimator]\nsway_pitch_hz = 3.0\nsway_noise = 1.0\n")
    assert bad.returncode == 65
    assert "unstable in the uncertainty set" in bad.stderr and "estimator.sway_noise (now 1)" in bad.stderr
    # The H∞ estimator (its γ bisection on the sway's model: DARE, seconds, not the 35 s of the recursion):
    # at κ 1.5 it is not stable on the set (as without the sway), at the default 3 it is.
    hinf = "[estimator]\nkind = 'hinf'\nsway_pitch_hz = 1.2\nsway_roll_hz = 0.8\n"
    bad = design(hinf + "kappa = 1.5\n")
    assert bad.returncode == 65 and "a larger estimator.kappa (now 1.5)" in bad.stderr, bad.stderr
    ok = design(hinf)
    assert ok.returncode == 0 and ok.stdout.count("8/8 vertices and 50/50 sampled rigs stable") == 3, ok.stdout


def test_a_daemon_restart_within_the_recording_keeps_its_last_run():
    """The telemetry's t starts again when the daemon restarts: the sway is read from the last run."""
    from types import SimpleNamespace

    from gspd.report import base_sway

    t1, t2 = np.arange(0.0, 8.0, DT), np.arange(0.0, 20.0, DT)
    att = np.zeros((len(t1) + len(t2), 3))
    att[len(t1):, 2] = math.radians(4.0) * np.sin(2 * math.pi * 0.7 * t2)
    att[:len(t1), 2] = math.radians(4.0) * np.sin(2 * math.pi * 1.9 * t1)  # the run before: another motion
    run = SimpleNamespace(t=np.concatenate([t1 + 100.0, t2]), attitude=att, command=np.zeros_like(att))
    sway = base_sway(run)
    assert sway["roll"]["dominant"] and sway["roll"]["frequency_hz"] == pytest.approx(0.7, abs=0.005)


def _watch(modelled=(0.0, 0.0, 0.0), seconds=20.0, sway_hz=1.8, amplitude_deg=4.0, t0=0.0, w=None, seed=0):
    """A SwayWatch fed as the daemon feeds it: 200 Hz, a pitch sway, a broadband yaw, a still roll;
    the status's one-axis-a-second updates. Returns the watch and the events."""
    from gspd.daemon.swaywatch import SwayWatch

    rng = np.random.default_rng(seed)
    w = w or SwayWatch(200.0, modelled)
    events, base = [], np.zeros(3)
    for k in range(int(seconds * 200)):
        t = t0 + k / 200
        base[0] = math.radians(amplitude_deg) * math.sin(2 * math.pi * sway_hz * t) + 2e-3 * rng.standard_normal()
        base[1] = 0.02 * rng.standard_normal()
        base[2] = 1e-4 * rng.standard_normal()
        w.add(t, base)
        if k % 200 == 199:
            events += w.update()
    return w, events


def test_the_daemon_watches_the_sway_and_says_what_the_config_should_model():
    """The daemon's live counterpart of the report: after 10 s of base, per axis the line and its
    share; a dominant one is announced once, with the config line to write, or the mismatch of
    the one the config models; it is announced again when it moves, and said over when it fades."""
    w, ev = _watch(seconds=9.9)
    assert ev == [] and w.status()["pitch"] is None
    w, ev = _watch(seconds=20.0)
    assert [e["axis"] for e in ev] == ["pitch"], ev
    assert ev[0]["frequency_hz"] == pytest.approx(1.8, abs=0.01) and ev[0]["amplitude_deg"] == pytest.approx(4.0, rel=0.1)
    assert "estimator.sway_pitch_hz = 1.80" in ev[0]["advice"] and "gspd design" in ev[0]["advice"]
    st = w.status()
    assert st["pitch"]["dominant"] and not st["yaw"]["dominant"] and st["window_s"] == pytest.approx(20.0, abs=0.2)
    _, ev = _watch(modelled=(1.2, 0.0, 0.0))
    assert "is 50 % off" in ev[0]["advice"] and "1.800 would model it" in ev[0]["advice"], ev
    _, ev = _watch(modelled=(1.8, 0.0, 0.0))
    assert ev[0]["advice"].startswith("modelled"), ev
    # a modelled sway the base does not show is said once, after a whole window
    _, ev = _watch(modelled=(0.0, 0.0, 0.8), seconds=29.0)
    assert [e["axis"] for e in ev] == ["pitch"], ev
    _, ev = _watch(modelled=(0.0, 0.0, 0.8), seconds=60.0)
    assert [e["axis"] for e in ev] == ["pitch", "roll"], ev
    assert ev[1]["frequency_hz"] is None and "sway_roll_hz = 0.8 is modelled, but the base has shown no sway on roll" in ev[1]["advice"]
    # the base keeps swaying: no new event; it changes pace by 10 %: announced again; it stops: over
    w, _ = _watch(seconds=20.0)
    w, ev = _watch(seconds=20.0, t0=20.0, w=w)
    assert ev == []
    w, ev = _watch(seconds=40.0, t0=40.0, w=w, sway_hz=1.98)
    assert [round(e["frequency_hz"], 1) for e in ev] == [2.0], ev
    w, ev = _watch(seconds=40.0, t0=80.0, w=w, amplitude_deg=0.0)
    assert len(ev) == 1 and ev[0]["frequency_hz"] is None and "over" in ev[0]["advice"], ev
    # a gap (the AHRS lost, SAFE) starts the window again
    w, _ = _watch(seconds=20.0, t0=200.0, w=w)
    assert w.span() == pytest.approx(20.0, abs=0.2)
    # a non-finite sample is left out, not analysed
    w.add(220.0, np.array([math.nan, 0.0, math.inf]))
    w, ev = _watch(seconds=5.0, t0=220.005, w=w)
    assert np.all(np.isfinite(w.x)) and w.lines[0].frequency_hz == pytest.approx(1.8, abs=0.01)


@pytest.mark.hil
def test_the_running_daemon_announces_the_base_sway(tmp_path):
    """The real daemon over ptys, the PID holding the platform on a base that sways on pitch at
    1.2 Hz and on roll at 0.8 Hz; the config models roll at 0.95 Hz. Within 10 s of base plus the
    3 s the watch takes to reach each axis, the events name the pitch line and the config line
    to write for it, and the roll model 16 % off; the status carries the lines."""
    import signal

    from test_hil import Rig

    base = ("[[base.sinusoid]]\naxis = 'pitch'\namplitude_deg = 4.0\nfrequency_hz = 1.2\n"
            "[[base.sinusoid]]\naxis = 'roll'\namplitude_deg = 5.0\nfrequency_hz = 0.8\n")
    r = Rig(tmp_path, scenario=base, config="[estimator]\nsway_roll_hz = 0.95\n")
    try:
        r.start()
        running = r.wait_mode("RUNNING", 45)
        end = time.monotonic() + 25.0
        while time.monotonic() < end:
            sway = {e["axis"]: e for e in r.sub.decoded("event") if e["kind"] == "sway"}
            if {"pitch", "roll"} <= set(sway):
                break
            assert r.daemon.poll() is None, r.daemon.stderr.read()
            time.sleep(0.2)
        assert set(sway) == {"pitch", "roll"}, sway
        p, q = sway["pitch"], sway["roll"]
        assert p["frequency_hz"] == pytest.approx(1.2, abs=0.02) and p["amplitude_deg"] == pytest.approx(4.0, rel=0.2), p
        assert "estimator.sway_pitch_hz = 1.2" in p["advice"] and p["modelled_hz"] == 0.0, p
        assert q["frequency_hz"] == pytest.approx(0.8, abs=0.02) and "estimator.sway_roll_hz = 0.95 is 16 % off" in q["advice"], q
        assert 10.0 <= min(p["t"], q["t"]) - running["t"] <= 20.0, (running["t"], p["t"], q["t"])
        end = time.monotonic() + 3.0  # the status that follows the second announcement (1 Hz)
        while not all((st := r.sub.latest("status")[-1]["sway"])[a] for a in ("pitch", "roll")) and time.monotonic() < end:
            time.sleep(0.2)
        assert st["pitch"]["dominant"] and st["roll"]["dominant"] and st["roll"]["modelled_hz"] == 0.95, st
        r.daemon.send_signal(signal.SIGTERM)
        assert r.daemon.wait(5) == 0
    finally:
        r.close()


@pytest.mark.slow
@pytest.mark.hil
def test_the_sway_workflow_from_the_daemons_advice_to_a_modelled_loop(tmp_path):
    """What a lab does, end to end over ptys on the demo walker (`make run`'s scenario): run the
    designed double loop, take the `sway` events' frequencies into the config, `gspd design`
    again, and run: the watch says both lines are modelled and the loop tracks better (0.857° →
    0.568° RMS measured by hand, docs/lab.md). About 100 s: `make soak`."""
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from test_hil import Rig

    demo = (Path(__file__).parent.parent / "sim/scenarios/demo.toml").read_text()

    def run(sub: str, extra: str) -> tuple[dict, float]:
        d = tmp_path / sub
        d.mkdir()
        r = Rig(d, scenario=demo, config=extra, configuration="idmpc/mixed", artifact=d / "c.json")
        try:
            p = subprocess.run([sys.executable, "-m", "gspd", "design", "--config", str(d / "rig.toml"), "--out", str(d / "c.json")],
                               capture_output=True, text=True, timeout=300)
            assert p.returncode == 0, p.stderr
            r.start(duration=32.0)
            running = r.wait_mode("RUNNING", 45)
            assert r.daemon.wait(60) == 0, r.daemon.stderr.read()
            sway = {e["axis"]: e for e in r.sub.decoded("event") if e["kind"] == "sway" and e["frequency_hz"]}
            err = np.array([m["error"] for m in r.sub.decoded("telemetry") if m["t"] >= running["t"] + 8.0])
            return sway, math.degrees(float(np.sqrt(np.mean(err ** 2))))
        finally:
            if r.daemon is not None and r.daemon.poll() is None:
                r.daemon.send_signal(signal.SIGTERM)
            r.close()

    first, rms0 = run("first", "")
    assert set(first) == {"pitch", "roll"}, first
    assert first["pitch"]["frequency_hz"] == pytest.approx(1.8, abs=0.02) and first["roll"]["frequency_hz"] == pytest.approx(0.9, abs=0.02)
    lines = "".join(f"sway_{a}_hz = {e['frequency_hz']}\n" for a, e in first.items())
    second, rms1 = run("second", "[estimator]\n" + lines)
    assert set(second) == {"pitch", "roll"} and all(e["advice"].startswith("modelled") for e in second.values()), second
    assert rms1 < 0.85 * rms0, (rms0, rms1)
