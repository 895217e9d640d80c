"""`gspd identify` on the virtual rig: servo and delay values the tool is not told, through the
devices' bytes; refusals for data that cannot be fitted; the fragment, --from and --apply."""

import math
import re
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from gspd import identify as idn
from gspd.config import AXES, config_from_dict, load_config
from gspd.io.mount import mount_matrix
from sim.scenario import scenario_from_dict

pytestmark = pytest.mark.design  # simulated rig time and least-squares fits: seconds each

TRUE = {"pitch": (7.3, 0.62, 700.0), "yaw": (11.0, 0.9, 300.0), "roll": (8.5, 0.5, 420.0)}
LATENCY = 0.009


def scenario(**extra):
    servos = {a: {"natural_freq_hz": f, "damping": z, "slew_deg_s": s} for a, (f, z, s) in TRUE.items()}
    return scenario_from_dict({"seed": 5, "servos": servos, "ahrs": {"latency_s": LATENCY}, **extra})


@pytest.fixture(scope="module")
def identified():
    cfg = load_config()
    sc = scenario()
    out = {}
    for i, a in enumerate(AXES):
        out[a] = idn.identify_axis(cfg, sc, i)
    return cfg, out


def test_each_axis_within_the_issue_figures(identified):
    cfg, out = identified
    serial = idn.string_time_s(cfg)
    for a, (rec, f) in out.items():
        wn, z, slew = TRUE[a]
        assert f.natural_freq_hz == pytest.approx(wn, rel=0.05), a
        assert f.damping == pytest.approx(z, rel=0.10), a
        assert f.slew_reached and f.slew_deg_s == pytest.approx(slew, rel=0.10), a
        # the virtual rig's own timing: the frame that takes each command, the instant each AHRS frame sampled
        truth = idn.command_wait(rec.t_cmd, serial, cfg["servo"]["frame_ms"] * 1e-3, rec.truth["frame_phase_s"]) + \
            float(np.mean(rec.t_meas - rec.truth["sample_t"]))
        assert abs(f.total_delay_s - truth) < 0.002, (a, f.total_delay_s, truth)
        assert all(math.isfinite(v) and v > 0 for v in f.ci.values())
        assert f.deadband_ci_us[0] <= 4.0 < f.deadband_ci_us[1]  # the scenario's dead band (Hitec: a few µs)
        assert rec.t_cmd[-1] <= 60.0  # one axis in at most a minute of rig time
        assert idn.reading_per_gyro(rec) == pytest.approx(1.0, abs=0.005), a  # the reading follows the gyro
        assert f.scale == pytest.approx(1.0, abs=0.002) and 0 < f.ci["scale"] < 0.002, a  # the config's µs per rad


def test_the_excitation_never_leaves_the_pulse_limits(identified):
    cfg, out = identified
    for a, (rec, _) in out.items():
        s = cfg["servos"][a]
        pulses = s["center_us"] + s["direction"] * rec.u * s["us_per_rad"]
        assert pulses.min() >= s["pulse_min_us"] - 0.5 and pulses.max() <= s["pulse_max_us"] + 0.5


def test_frames_read_in_bursts_are_reported_as_a_stalled_host(identified):
    """The lockstep rig reads every millisecond: nothing late. The same record with 2 % of its frames
    held back 30 ms (a host that stalled) says so."""
    _, out = identified
    rec, _ = out["roll"]
    assert idn.late_share(rec)[0] == 0.0
    t = rec.t_meas.copy()
    t[1000:1000 + len(t) // 50] += 0.030
    share, worst = idn.late_share(idn.Record(rec.axis, rec.t_cmd, rec.u, t, rec.y, rec.t_sensor))
    assert share == pytest.approx(0.02, abs=0.002) and 0.030 <= worst < 0.040


def test_a_wide_dead_band_is_found_on_the_staircase():
    cfg = load_config()
    sc = scenario_from_dict({"seed": 3, "servos": {"roll": {"natural_freq_hz": 8.5, "damping": 0.5, "slew_deg_s": 420.0,
                                                            "deadband_us": 9.0}}})
    rec, f = idn.identify_axis(cfg, sc, 2)
    assert f.deadband_ci_us == (9.0, 10.0) and f.natural_freq_hz == pytest.approx(8.5, rel=0.05)
    assert tomllib.loads(idn.fragment([f], cfg))["servos"]["roll"]["deadband_us"] == 9.5


def test_a_servo_that_does_not_respond_is_refused():
    cfg = load_config()
    sc = scenario(**{"servos": {"yaw": {"channel": 7}}})  # the yaw servo is not where the config says
    rec = idn.run(cfg, sc, 1)
    with pytest.raises(idn.IdentifyError, match="does not respond"):
        idn.check(rec, cfg)


def test_a_servo_that_turns_the_other_way_is_refused_naming_the_key():
    """A servo mounted mirrored (the rig's direction is not the config's): fitted as it was, the model
    ended at the fit's bounds (0.5 Hz, ζ 5, 100 ms) and its fragment's set was [-26, 28]; under the
    daemon every controller ran the axis to its travel stop (32-33° RMS on the compare scenario)."""
    cfg = load_config()
    rec = idn.run(cfg, scenario(servos={"roll": {"direction": -1}}), 2)
    with pytest.raises(idn.IdentifyError, match=r"roll: the platform turned against the command \(-0\.9.*set servos\.roll\.direction = -1"):
        idn.check(rec, cfg)
    with pytest.raises(idn.IdentifyError, match="the fit ended at the bound of its natural frequency"):
        idn.fit(rec, cfg)  # and a fit that stops at its bounds is no number either, whatever the cause
    flipped = config_from_dict({"servos": {"roll": {"direction": -1}}})  # the config that says so: the same rig passes
    idn.check(idn.run(flipped, scenario(servos={"roll": {"direction": -1}}), 2), flipped)


@pytest.mark.parametrize("true, told, axis, seen", [
    ((90.0, 0.0, 0.0), (0.0, 0.0, 0.0), 2, r"commanding roll turned the platform about what the AHRS reads as its right \(pitch\) axis"),
    ((0.0, 0.0, 180.0), (0.0, 0.0, 0.0), 0, r"the AHRS reads the platform tilted by 180°"),
    ((10.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, r"\(10° from its pitch axis"),
    ((20.0, -90.0, 0.0), (0.0, 0.0, 0.0), 0, r"\(20° from its pitch axis"),
    ((0.0, 90.0, 0.0), (90.0, 0.0, 0.0), 2, r"about what the AHRS reads as its up \(yaw\) axis.*says \(yaw 90°"),
])
def test_a_sensor_mounted_turned_is_refused_naming_the_mount_that_reads_it(true, told, axis, seen):
    """A YEI mounted turned on the platform (where its cable fits) reads a roll as its pitch: read as it
    is, every controller swung by 22-71° RMS on the compare scenario, and identify said the base moved.
    The refusal names the mount that reads the run right, and that config passes on every axis."""
    keys = ("yaw_deg", "pitch_deg", "roll_deg")
    sc = scenario(ahrs={"latency_s": LATENCY, "mount": dict(zip(keys, true))})
    cfg = config_from_dict({"ahrs": {"mount": dict(zip(keys, told))}})
    with pytest.raises(idn.IdentifyError, match=seen) as exc:
        idn.check(idn.run(cfg, sc, axis), cfg)
    hint = re.search(r"set \[ahrs\.mount\] yaw_deg = (\S+), pitch_deg = (\S+), roll_deg = (-?\d+)", str(exc.value))
    assert hint, str(exc.value)
    mount = dict(zip(keys, map(float, hint.groups())))
    assert np.allclose(mount_matrix(mount), mount_matrix(dict(zip(keys, true))), atol=1e-9), mount
    right = config_from_dict({"ahrs": {"mount": mount}})
    idn.check(idn.run(right, sc, 1), right)
    idn.check(idn.run(right, sc, axis), right)


def test_a_heading_across_180_is_one_turn():
    """The AHRS's yaw is the sensor's heading (magnetic north, unless tared): a rig facing south reads
    ±180°, and a yaw run crosses it. The record is unwrapped: the turn is the servo's, not 360°."""
    cfg = load_config()
    sc = scenario(base={"step": [{"axis": "yaw", "at": 0.0, "amplitude_deg": 90.0, "rise_s": 0.001}] * 2})
    rec, level = idn.run(cfg, sc, 1), idn.run(cfg, scenario(), 1)
    assert abs(np.degrees(rec.y[0, 1])) > 179.0
    assert abs(np.degrees(np.ptp(rec.y[:, 1]) - np.ptp(level.y[:, 1]))) < 1.0  # 360° more, wrapped
    idn.check(rec, cfg)


@pytest.mark.parametrize("k", [0.9, 1.15])
def test_a_servo_that_turns_more_or_less_per_us_than_the_config_says_is_measured(k):
    """A hobby servo's turn per µs is approximate (Hitec's "1000 µs per 90°"). One whose µs per rad
    is 10 % under or 15 % over the config's: the fit measures its turn per commanded angle, and the
    fragment gives the µs per rad. Fitted at the config's scale, as before, roll's ωn came out 15 %
    low and 23 % high (yaw's 49 % low and 270 % high), and nothing said why."""
    cfg = load_config()
    us = cfg["servos"]["roll"]["us_per_rad"] * k
    sc = scenario(servos={"roll": {"natural_freq_hz": 8.5, "damping": 0.5, "slew_deg_s": 420.0, "us_per_rad": us}})
    _, f = idn.identify_axis(cfg, sc, 2)
    assert f.scale == pytest.approx(1 / k, rel=0.002)
    assert f.natural_freq_hz == pytest.approx(8.5, rel=0.05) and f.damping == pytest.approx(0.5, rel=0.10)
    assert f.slew_reached and f.slew_deg_s == pytest.approx(420.0, rel=0.10)
    assert tomllib.loads(idn.fragment([f], cfg))["servos"]["roll"]["us_per_rad"] == pytest.approx(us, rel=0.002)


def test_a_compass_pulled_by_a_magnet_is_refused_naming_the_key():
    """With the compass on, 10° of magnet at the yaw servo (the virtual sensor's model) moves the
    heading with the servo's angle: the yaw reads 1.17× what the AHRS's gyro turned, which the fit
    would take for the servo. Refused, naming ahrs.compass; with the compass off the same rig is
    identified within the issue's figures. Pitch, which the magnet does not pull, passes."""
    sc = scenario(ahrs={"latency_s": LATENCY, "magnetic_yaw_error_deg": 10.0})
    on = load_config()
    rec = idn.run(on, sc, 1)
    assert idn.reading_per_gyro(rec) == pytest.approx(1.17, abs=0.02)
    with pytest.raises(idn.IdentifyError, match=r"yaw turned 1\.1\d× what its own gyro measured.*ahrs\.compass = false"):
        idn.check(rec, on)
    idn.check(idn.run(on, sc, 0), on)
    off = config_from_dict({"ahrs": {"compass": False}})
    _, f = idn.identify_axis(off, sc, 1)
    wn, z, slew = TRUE["yaw"]
    assert f.natural_freq_hz == pytest.approx(wn, rel=0.05) and f.damping == pytest.approx(z, rel=0.10)


def test_the_gyro_is_kept_in_the_recording_and_one_without_it_still_fits(tmp_path, identified):
    _, out = identified
    rec, _ = out["pitch"]
    idn.save(rec, tmp_path / "p.mcap")
    back = idn.load(tmp_path / "p.mcap")
    assert back.gyro is not None and np.array_equal(back.gyro, rec.gyro)
    old = idn.Record(rec.axis, rec.t_cmd, rec.u, rec.t_meas, rec.y, rec.t_sensor)  # a recording from before
    idn.save(old, tmp_path / "old.mcap")
    assert idn.load(tmp_path / "old.mcap").gyro is None and idn.reading_per_gyro(old) is None
    idn.check(old, load_config())


def test_a_moving_base_is_refused():
    cfg = load_config()
    sc = scenario(base={"sinusoid": [{"axis": "roll", "amplitude_deg": 2.0, "frequency_hz": 0.5}]})
    rec = idn.run(cfg, sc, 0)
    with pytest.raises(idn.IdentifyError, match="base moved"):
        idn.check(rec, cfg)


@pytest.mark.cli
def test_cli_run_from_and_apply(tmp_path):
    (tmp_path / "sc.toml").write_text("[servos.roll]\nnatural_freq_hz = 8.5\ndamping = 0.5\nslew_deg_s = 420.0\n")
    (tmp_path / "rig.toml").write_text('[rig]\nname = "lab"\n')
    run = [sys.executable, "-m", "gspd", "identify", "--config", str(tmp_path / "rig.toml"), "--axis", "roll"]
    r = subprocess.run(run + ["--scenario", str(tmp_path / "sc.toml"), "--out", str(tmp_path / "a"), "--apply"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    frag = tomllib.loads((tmp_path / "a" / "identified.toml").read_text())
    assert frag["servos"]["roll"]["natural_freq_hz"] == pytest.approx(8.5, rel=0.05)
    new = load_config(tmp_path / "rig.identified.toml")
    assert new["servos"]["roll"]["slew_deg_s"] == pytest.approx(420, rel=0.1) and new["rig"]["name"] == "lab"
    assert new["servos"]["roll"]["us_per_rad"] == pytest.approx(1000.0 / (math.pi / 2), rel=0.002)  # the rig's own
    assert (tmp_path / "rig.toml").read_text() == '[rig]\nname = "lab"\n'  # never written over
    # the knobs were tuned for other servos: the run says to re-tune for the identified ones
    assert f"gspd tune --config {tmp_path / 'rig.identified.toml'}" in r.stdout and "gspd tune --pid" in r.stdout
    assert (tmp_path / "a" / "roll.png").stat().st_size > 10_000
    # a second run into the same folder is refused before it runs, the first run's recording kept
    kept = (tmp_path / "a" / "roll.mcap").read_bytes()
    twice = subprocess.run(run + ["--scenario", str(tmp_path / "sc.toml"), "--out", str(tmp_path / "a")],
                           capture_output=True, text=True, timeout=60)
    assert twice.returncode == 73 and "holds roll.mcap of an earlier run" in twice.stderr and "--overwrite" in twice.stderr
    assert "identifying" not in twice.stdout and (tmp_path / "a" / "roll.mcap").read_bytes() == kept
    replaced = subprocess.run(run + ["--scenario", str(tmp_path / "sc.toml"), "--out", str(tmp_path / "a"), "--overwrite"],
                              capture_output=True, text=True, timeout=300)
    assert replaced.returncode == 0, replaced.stderr
    again = subprocess.run(run + ["--from", str(tmp_path / "a"), "--out", str(tmp_path / "b")], capture_output=True, text=True,
                           timeout=300)
    assert again.returncode == 0, again.stderr
    assert (tmp_path / "b" / "identified.toml").read_text() == (tmp_path / "a" / "identified.toml").read_text()
    (tmp_path / "junk.mcap").write_bytes(b"not a record")
    bad = subprocess.run(run + ["--from", str(tmp_path / "junk.mcap"), "--out", str(tmp_path / "c")], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 65 and "not an MCAP file" in bad.stderr and "Traceback" not in bad.stderr


def test_a_recording_without_the_identify_channels_is_refused(tmp_path):
    """A gspd record file (the daemon's telemetry) has no frame timestamps: refused, naming what is missing."""
    import json

    from mcap.writer import Writer

    path = tmp_path / "run.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="test")
        sid = w.register_schema(name="gspd.telemetry", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="gspd/lab/telemetry", message_encoding="json", schema_id=sid)
        w.add_message(cid, log_time=1, data=json.dumps({"t": 0.0}).encode(), publish_time=1)
        w.finish()
    with pytest.raises(idn.IdentifyError, match=r"no gspd/<rig>/identify/command or identify/frame channel.*gspd/lab/telemetry"):
        idn.load(path)


@pytest.mark.parametrize("k", [1.0, 0.88])
def test_a_slew_the_travel_cannot_reach_is_a_lower_bound_not_a_number(k):
    """A slow servo with a fast slew (6 Hz, 1100 °/s): no step within the travel drives it to its
    slew limit, so the fit says so and the fragment keeps the config's value. The bound is the
    fastest the fitted servo turned: the fit's slew is free above it, and with the servo's turn
    per µs fitted too (at 0.88× the config's µs per rad) it wandered to 4264 °/s."""
    cfg = load_config()
    us = cfg["servos"]["pitch"]["us_per_rad"] * k
    sc = scenario_from_dict({"seed": 2, "servos": {"pitch": {"natural_freq_hz": 6.0, "damping": 0.75, "slew_deg_s": 1100.0,
                                                             "us_per_rad": us}}})
    rec, f = idn.identify_axis(cfg, sc, 0)
    assert not f.slew_reached and 300 < f.slew_deg_s < 1100 and math.isinf(f.ci["slew_deg_s"])
    assert f.natural_freq_hz == pytest.approx(6.0, rel=0.05)
    frag = tomllib.loads(idn.fragment([f], cfg))
    assert "slew_deg_s" not in frag["servos"]["pitch"]


@pytest.mark.hil
def test_identify_on_the_ports_of_gspd_sim(tmp_path):
    """As deployed: the virtual rig behind ptys, the daemon's links and hand-shakes, wall-clock time;
    its roll servo turns 1.1× per µs what the config says."""
    us = config_from_dict({})["servos"]["roll"]["us_per_rad"] / 1.1
    (tmp_path / "sc.toml").write_text(f"[servos.roll]\nnatural_freq_hz = 8.5\ndamping = 0.5\nslew_deg_s = 420.0\nus_per_rad = {us!r}\n")
    sim = subprocess.Popen([sys.executable, "-m", "gspd", "sim", "--scenario", str(tmp_path / "sc.toml"), "--run-dir",
                            str(tmp_path / "run"), "--duration", "120"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        while sim.stdout.readline().strip() != "ready":
            assert sim.poll() is None, sim.stderr.read()
        (tmp_path / "rig.toml").write_text('[ahrs]\nport = "run/ahrs"\n[servo]\nport = "run/servo"\n')
        r = subprocess.run([sys.executable, "-m", "gspd", "identify", "--config", str(tmp_path / "rig.toml"), "--axis", "roll",
                            "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
    finally:
        sim.terminate()
        _, sim_err = sim.communicate(timeout=10)
    frag = tomllib.loads((tmp_path / "out" / "identified.toml").read_text())["servos"]["roll"]
    # wall-clock time on a shared machine: when the tool itself says the host stalled, or the
    # virtual rig says it fell behind real time (its devices took the host's bytes late, which no
    # real device does), the numbers are held to a looser band: both said they are less sure
    k = 3 if "the host was stalled" in r.stdout or "behind real time" in sim_err else 1
    assert frag["natural_freq_hz"] == pytest.approx(8.5, rel=0.05 * k)
    assert frag["damping"] == pytest.approx(0.5, rel=0.10 * k)
    assert frag["slew_deg_s"] == pytest.approx(420.0, rel=0.10 * k)
    assert frag["us_per_rad"] == pytest.approx(us, rel=0.01 * k)


@pytest.mark.hil
def test_identify_without_a_rig_says_which_port(tmp_path):
    (tmp_path / "rig.toml").write_text('[ahrs]\nport = "nowhere/ahrs"\n[servo]\nport = "nowhere/servo"\n')
    r = subprocess.run([sys.executable, "-m", "gspd", "identify", "--config", str(tmp_path / "rig.toml"), "--axis", "roll",
                        "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 65 and "nowhere/ahrs" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.hil
def test_identify_stopped_mid_run_parks_the_servo_and_says_so(tmp_path):
    """SIGTERM (or a hang-up, or Ctrl-C) while a servo is being excited: the safe pose is sent, and the
    tool says in one line what stopped it (exit 128 + the signal), no traceback."""
    import signal

    sim = subprocess.Popen([sys.executable, "-m", "gspd", "sim", "--run-dir", str(tmp_path / "run"), "--duration", "120"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ident = None
    try:
        while sim.stdout.readline().strip() != "ready":
            assert sim.poll() is None, sim.stderr.read()
        (tmp_path / "rig.toml").write_text('[ahrs]\nport = "run/ahrs"\n[servo]\nport = "run/servo"\n')
        ident = subprocess.Popen([sys.executable, "-m", "gspd", "identify", "--config", str(tmp_path / "rig.toml"), "--axis",
                                  "roll", "--out", str(tmp_path / "out")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        pulses = lambda line: [int(x) for x in line.split("pulse_us[")[1].split("]")[0].split()]  # noqa: E731
        while True:  # the rig prints its pulses once a second: wait for the roll servo to be moving
            line = sim.stdout.readline()
            assert line and ident.poll() is None, (line, ident.poll())
            if line.startswith("t=") and pulses(line)[2] != 1500:
                break
        ident.send_signal(signal.SIGTERM)
        _, err = ident.communicate(timeout=30)
        assert ident.returncode == 128 + signal.SIGTERM, err
        assert "gspd identify: stopped by SIGTERM" in err and "Traceback" not in err
        line, seen = "", 0
        while not (line.startswith("t=") and pulses(line) == [1500, 1500, 1500]):
            line = sim.stdout.readline()
            seen += line.startswith("t=")
            assert line and seen <= 5, f"the rig did not show the safe pose within 5 s of the stop: {line}"
    finally:
        for p in (ident, sim):
            if p is not None and p.poll() is None:
                p.terminate()
                p.wait(10)


def test_an_identification_recording_given_to_report_says_where_it_goes(tmp_path):
    """The other way round: gspd report of gspd identify's recording points at `identify --from`."""
    import subprocess
    import sys

    rec = idn.Record(0, np.array([0.0, 0.01]), np.array([0.0, 0.1]), np.array([0.0, 0.01]), np.zeros((2, 3)), np.array([0.0, 0.01]))
    idn.save(rec, tmp_path / "pitch.mcap", "lab")
    r = subprocess.run([sys.executable, "-m", "gspd", "report", str(tmp_path / "pitch.mcap"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 65 and "an identification recording: `gspd identify --from` reads it" in r.stderr, r.stderr
