"""The base's sway found in a recording (gspd.sway, and `gspd report`'s section on it)."""

import math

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
    # at the default κ 1.5 it is not stable on the set (as without the sway), at 3 it is.
    hinf = "[estimator]\nkind = 'hinf'\nsway_pitch_hz = 1.2\nsway_roll_hz = 0.8\n"
    bad = design(hinf)
    assert bad.returncode == 65 and "a larger estimator.kappa (now 1.5)" in bad.stderr, bad.stderr
    ok = design(hinf + "kappa = 3.0\n")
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
