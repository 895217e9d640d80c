"""`gspd report a.mcap b.mcap`: the controllers recorded runs had, compared side by side, on
recordings made here with known errors (no rig: the figures are checked against the numbers put in)."""

import json
import math
import subprocess
import sys

import pytest
from mcap.writer import Writer

from gspd.report import ReportError, compare, load, segments

pytestmark = pytest.mark.cli

DT = 0.02  # 50 Hz, as a recording at decimation 4


def _stretch(t0: float, seconds: float, mode: str, err_deg: float, base_deg: float, freq: float = 1.0):
    """Telemetry samples: a pitch error sin of `err_deg` amplitude, a base sway of `base_deg` on roll
    (the attitude less the command), yaw still."""
    out = []
    for k in range(int(round(seconds / DT))):
        t = t0 + k * DT
        e = math.radians(err_deg) * math.sin(2 * math.pi * freq * t)
        b = math.radians(base_deg) * math.sin(2 * math.pi * 0.8 * t)
        att = [e, 0.0, 0.0]
        out.append({"v": 1, "t": t, "seq": k, "mode": mode, "faults": 0, "fresh": True, "attitude": att,
                    "rate": [0.0, 0.0, 0.0], "reference": [0.0, 0.0, 0.0], "error": att, "base": [0.0, 0.0, b],
                    "command": [0.0, 0.0, -b], "pulse_us": [1500, 1500, 1500], "tick": {"compute_us": 500, "jitter_us": 20}})
    return out


def write(path, parts):
    """`parts`: (configuration, telemetry samples[, more status fields]); a status naming the
    configuration before each."""
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        ch = {k: w.register_channel(f"gspd/lab/{k}", "json", sid) for k in ("telemetry", "status", "event")}
        n = 0
        for conf, samples, *more in parts:
            n += 1
            w.add_message(ch["status"], log_time=n, publish_time=n, data=json.dumps(
                {"v": 1, "t": samples[0]["t"], "mode": samples[0]["mode"], "faults": 0, "configuration": conf,
                 **(more[0] if more else {})}).encode())
            for m in samples:
                n += 1
                w.add_message(ch["telemetry"], log_time=n, publish_time=n, data=json.dumps(m).encode())
        w.finish()
    return path


def rms_of_sin(amplitude_deg: float) -> float:
    return amplitude_deg / math.sqrt(2)


def test_stretches_are_split_by_configuration_mode_and_restart(tmp_path):
    f = write(tmp_path / "run.mcap", [("pid", _stretch(0.0, 3.0, "RUNNING", 2.0, 3.0)),
                                      ("pid", _stretch(3.0, 1.0, "SAFE", 0.0, 3.0)),
                                      ("idmpc/mixed", _stretch(4.0, 3.0, "RUNNING", 1.0, 3.0)),
                                      ("pid", _stretch(7.0, 2.5, "DEGRADED", 1.0, 3.0)),
                                      ("idmpc/mixed", _stretch(0.0, 2.5, "RUNNING", 1.0, 3.0))])  # restarted: t from 0
    rec = load(f)
    got = [(label, int(mask.sum())) for label, mask in segments(rec)]
    assert got == [("pid", 150), ("idmpc/mixed", 150), ("pid (DEGRADED)", 125), ("idmpc/mixed", 125)]


def test_two_recordings_compared_against_the_first(tmp_path):
    a = write(tmp_path / "pid.mcap", [("pid", _stretch(0.0, 4.0, "RUNNING", 2.0, 3.0))])
    b = write(tmp_path / "dl.mcap", [("idmpc/mixed", _stretch(0.0, 4.0, "RUNNING", 1.0, 6.0)),
                                     ("mpc/hinf", _stretch(4.0, 1.0, "RUNNING", 0.5, 6.0))])  # under 2 s: left out
    s = compare([a, b], tmp_path / "out", log=lambda *_: None)
    assert s["compared"] and [r["label"] for r in s["rows"]] == ["pid: pid", "dl: idmpc/mixed"]
    pid, dl = s["rows"]
    # the error is on pitch alone: the 3-axis RMS is the pitch RMS ÷ √3
    assert pid["per_axis_tracking_rms"]["pitch"] == pytest.approx(rms_of_sin(2.0), rel=1e-3)
    assert dl["tracking_rms"] == pytest.approx(rms_of_sin(1.0) / math.sqrt(3), rel=1e-3)
    assert dl["tracking_rms_over_first"] == pytest.approx(0.5, rel=1e-3)
    # the base (the attitude less the command): roll 3° then 6° in amplitude, all of it taken out; on
    # pitch the servo stood still while the platform moved, so all of that motion went through; yaw
    # still (no share to take)
    assert pid["base_rms"]["roll"] == pytest.approx(rms_of_sin(3.0), rel=2e-2)
    assert dl["error_over_base"]["roll"] == 0.0 and dl["error_over_base"]["yaw"] is None
    assert dl["error_over_base"]["pitch"] == pytest.approx(1.0)
    assert dl["base_unlike_first"] == ["pitch", "roll"] and pid["base_unlike_first"] == []
    assert s["too_short"] == ["dl: mpc/hinf"]
    out = tmp_path / "out"
    for name in ("pid", "dl"):  # each file's own report beside the comparison
        assert (out / name / "summary.md").exists() and (out / name / "attitude.png").stat().st_size > 10_000
    md = (out / "compare.md").read_text()
    assert "| dl: idmpc/mixed | lab | 4.0 | 0.408 | 0.50 |" in md
    assert "dl: idmpc/mixed: the base moved more than 1.25× unlike the first stretch's on pitch, roll" in md
    assert "Left out, under 2 s: dl: mpc/hinf" in md
    assert (out / "compare.png").stat().st_size > 10_000
    assert json.loads((out / "compare.json").read_text())["rows"][1]["tracking_rms_over_first"] == pytest.approx(0.5, rel=1e-3)


def gspd(*args):
    return subprocess.run([sys.executable, "-m", "gspd", *args], capture_output=True, text=True, timeout=120)


def test_the_cli_compares_and_refuses_a_bad_file_before_making_anything(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = write(tmp_path / "a" / "run.mcap", [("pid", _stretch(0.0, 3.0, "RUNNING", 2.0, 3.0))])
    b = write(tmp_path / "b" / "run.mcap", [("idmpc/mixed", _stretch(0.0, 3.0, "RUNNING", 1.5, 3.0))])
    r = gspd("report", str(a), str(b), "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "run" / "summary.md").exists() and (tmp_path / "out" / "run-2" / "summary.md").exists()
    assert "0.75 |" in (tmp_path / "out" / "compare.md").read_text()
    assert "2 controller stretches compared" in r.stdout
    # a single run that switched controller compares within itself, in its own folder
    one = write(tmp_path / "switch.mcap", [("pid", _stretch(0.0, 3.0, "RUNNING", 2.0, 3.0)),
                                           ("mpc/hinf", _stretch(3.0, 3.0, "RUNNING", 0.5, 3.0))])
    r = gspd("report", str(one), "--out", str(tmp_path / "one"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "one" / "summary.md").exists() and "| mpc/hinf | lab | 3.0 |" in (tmp_path / "one" / "compare.md").read_text()
    # one stretch alone: its report, no comparison and nothing said of one
    r = gspd("report", str(a), "--out", str(tmp_path / "single"))
    assert r.returncode == 0 and not (tmp_path / "single" / "compare.md").exists() and "comparison" not in r.stdout
    # into the folder of an earlier comparison: that one is not left to read as this report's
    r = gspd("report", str(a), "--out", str(tmp_path / "one"))
    assert r.returncode == 0 and not (tmp_path / "one" / "compare.md").exists() and not (tmp_path / "one" / "compare.png").exists()
    assert "removed the comparison an earlier report left in" in r.stdout
    # a bad or missing second file: one line, and no --out folder made
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap at all" * 20)
    r = gspd("report", str(a), str(bad), "--out", str(tmp_path / "x"))
    assert r.returncode == 65 and "bad.mcap: not an MCAP file" in r.stderr and not (tmp_path / "x").exists()
    assert len(r.stderr.strip().splitlines()) == 1
    r = gspd("report", str(a), str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "y"))
    assert r.returncode == 66 and "nope.mcap: no such file" in r.stderr and not (tmp_path / "y").exists()


def test_a_sway_adopted_mid_run_splits_the_run_before_and_after(tmp_path):
    """A daemon with `estimator.sway_adopt` models a sway mid-run: its status's sway_model_hz names
    it, and the comparison has the stretch before and the one after as two rows."""
    f = write(tmp_path / "adopt.mcap", [("idmpc/mixed", _stretch(0.0, 4.0, "RUNNING", 2.0, 3.0), {"sway_model_hz": [0.0, 0.0, 0.0]}),
                                        ("idmpc/mixed", _stretch(4.0, 4.0, "RUNNING", 1.0, 3.0), {"sway_model_hz": [1.8, 0.0, 0.9]})])
    s = compare([f], tmp_path / "out", log=lambda *_: None)
    rows = s["rows"]
    assert s["compared"] and [r["configuration"] for r in rows] == ["idmpc/mixed", "idmpc/mixed + sway pitch 1.80 Hz, roll 0.90 Hz"], rows
    assert rows[1]["tracking_rms_over_first"] == pytest.approx(0.5, rel=0.05)


def test_a_daemon_restart_within_a_recording_keeps_the_time_axis_moving_forward(tmp_path):
    """The telemetry's t starts again at a restart: the report places the later run after the first
    at the recorder's time between them, the transitions with it, and draws no line across."""
    from gspd.report import _broken, as_run, report, timeline

    first = _stretch(100.0, 6.0, "RUNNING", 2.0, 3.0)
    second = _stretch(0.5, 10.5, "RUNNING", 1.0, 3.0)
    path = tmp_path / "restart.mcap"
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        ch = {k: w.register_channel(f"gspd/lab/{k}", "json", sid) for k in ("telemetry", "status", "event")}

        def put(kind, body, received_s):
            ns = int(round((1000.0 + received_s) * 1e9))
            w.add_message(ch[kind], log_time=ns, publish_time=ns, data=json.dumps(body).encode())

        put("status", {"v": 1, "t": 100.0, "mode": "RUNNING", "faults": 0, "configuration": "pid"}, 0.0)
        for m in first:
            put("telemetry", m, m["t"] - 100.0)  # received 0–6 s into the recording
        put("event", {"v": 1, "t": 105.99, "kind": "transition", "from": "RUNNING", "to": "STOPPING", "reason": "signal"}, 6.0)
        put("event", {"v": 1, "t": 0.4, "kind": "transition", "from": "STARTING", "to": "RUNNING", "reason": "start-up complete"}, 8.9)
        for m in second:
            put("telemetry", m, 9.0 + m["t"] - 0.5)  # 3 s later: the daemon started again, its clock from 0
        w.finish()
    rec = load(path)
    tl = timeline(rec)
    assert tl.starts == [0, len(first)] and (tl.t[1:] > tl.t[:-1]).all()
    assert tl.t[len(first)] == pytest.approx(first[-1]["t"] + (9.0 - (first[-1]["t"] - 100.0)), abs=1e-6)  # 109.0
    drawn = _broken(as_run(rec), tl.starts)
    assert len(drawn.t) == len(tl.t) + 1 and math.isnan(drawn.attitude[len(first), 0])  # no line across the restart
    s = report(path, tmp_path / "out", log=lambda *_: None, rec=rec)
    assert s["t_start_s"] == 100.0 and s["t_end_s"] == pytest.approx(109.0 + 10.48, abs=1e-6)
    assert [round(d["daemon_t_start_s"], 2) for d in s["daemon_runs"]] == [100.0, 0.5]
    assert [round(e["t"], 2) for e in s["transitions"]] == [105.99, 108.9] and s["transitions"][1]["daemon_t"] == 0.4
    assert s["sway"]["roll"]["frequency_hz"] == pytest.approx(0.8, abs=0.01)  # the last run's 10.5 s
    md = (tmp_path / "out" / "summary.md").read_text()
    assert "The daemon restarted within the recording" in md and "2 runs, daemon time 100.0–106.0 s and 0.5–11.0 s" in md, md
    assert "- t = 108.90 s [0.40 s]: STARTING → RUNNING (start-up complete)" in md


def test_a_recording_of_two_rigs_is_two_runs_compared(tmp_path):
    """`gspd record` takes every rig by default: two daemons' telemetry is never read as one run."""
    path = tmp_path / "both.mcap"
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        n = 0
        for rig, conf in (("east", "pid"), ("west", "idmpc/mixed")):
            st = w.register_channel(f"gspd/{rig}/status", "json", sid)
            w.add_message(st, log_time=n, publish_time=n, data=json.dumps(
                {"v": 1, "t": 0.0, "mode": "RUNNING", "faults": 0, "configuration": conf}).encode())
        chans = {rig: w.register_channel(f"gspd/{rig}/telemetry", "json", sid) for rig in ("east", "west")}
        east, west = _stretch(10.0, 4.0, "RUNNING", 2.0, 3.0), _stretch(0.0, 4.0, "RUNNING", 1.0, 3.0)
        for a, b in zip(east, west):  # interleaved as they arrive, each on its own clock
            for rig, m in (("east", a), ("west", b)):
                n += 1
                w.add_message(chans[rig], log_time=n * 10_000_000, publish_time=n, data=json.dumps(m).encode())
        w.finish()
    with pytest.raises(ReportError, match="holds rigs east, west: name one"):
        load(path)
    r = gspd("report", str(path), "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    cmp = json.loads((tmp_path / "out" / "compare.json").read_text())
    assert [row["label"] for row in cmp["rows"]] == ["both-east: pid", "both-west: idmpc/mixed"]
    assert cmp["rows"][1]["tracking_rms_over_first"] == pytest.approx(0.5, rel=1e-3)
    east_summary = json.loads((tmp_path / "out" / "both-east" / "summary.json").read_text())
    assert east_summary["rig"] == "east" and east_summary["daemon_runs"] == [
        {"daemon_t_start_s": 10.0, "daemon_t_end_s": pytest.approx(13.98), "t_start_s": 10.0}]
    r = gspd("report", str(path), "--rig", "west", "--out", str(tmp_path / "w"))
    assert r.returncode == 0 and json.loads((tmp_path / "w" / "summary.json").read_text())["rig"] == "west"
    r = gspd("report", str(path), "--rig", "north", "--out", str(tmp_path / "n"))
    assert r.returncode == 65 and "no telemetry of rig 'north' (rigs with telemetry: east, west)" in r.stderr
    assert not (tmp_path / "n").exists()


def test_a_long_recording_is_drawn_by_its_extremes_and_read_as_columns(tmp_path):
    """An hour at 200 Hz is 720 000 records: held as columns, drawn thinned to each slice's extremes,
    every peak where it was, no line across a restart."""
    import numpy as np

    from gspd.report import DRAWN_BUCKETS, _broken, as_run

    first = _stretch(0.0, 400.0, "RUNNING", 2.0, 3.0, freq=1.3)
    second = _stretch(0.0, 300.0, "RUNNING", 1.0, 3.0, freq=0.7)
    second[1234]["attitude"][2] = math.radians(9.0)  # one spike: it must be drawn
    f = write(tmp_path / "long.mcap", [("pid", first), ("pid", second)])
    rec = load(f)
    assert len(rec.telemetry) == len(first) + len(second) and rec.telemetry.column("attitude").shape == (35000, 3)
    run = as_run(rec)
    drawn = _broken(run, [0, len(first)])
    assert len(drawn.t) < 0.5 * len(run.t) and len(drawn.t) <= 2 * 15 * DRAWN_BUCKETS + 4
    for name in ("attitude", "command", "reference"):
        full, thin = getattr(run, name), getattr(drawn, name)
        assert np.array_equal(np.nanmax(thin, axis=0), full.max(axis=0)) and np.array_equal(np.nanmin(thin, axis=0), full.min(axis=0))
    gap = np.flatnonzero(np.isnan(drawn.attitude[:, 0]))
    assert len(gap) == 1 and drawn.t[gap[0] - 1] <= run.t[len(first) - 1] < run.t[len(first)] <= drawn.t[gap[0] + 1]
    bad = write(tmp_path / "bad.mcap", [("pid", [{k: v for k, v in first[0].items() if k != "attitude"}])])
    r = gspd("report", str(bad), "--out", str(tmp_path / "b"))
    assert r.returncode == 65 and "a telemetry record without the fields a report reads (KeyError: 'attitude'" in r.stderr


def test_a_recording_in_which_the_loop_never_ran_says_its_figures_are_of_the_safe_pose(tmp_path):
    from gspd.report import report

    f = write(tmp_path / "safe.mcap", [("pid", _stretch(0.0, 3.0, "SAFE", 0.5, 2.0))])
    s = report(f, tmp_path / "out", log=lambda *_: None)
    assert s["loop_ran"] is False
    md = (tmp_path / "out" / "summary.md").read_text()
    assert "## Metrics (over the whole recording: the loop never ran in it" in md and "while RUNNING" not in md
    f = write(tmp_path / "ran.mcap", [("pid", _stretch(0.0, 3.0, "RUNNING", 0.5, 2.0))])
    assert report(f, tmp_path / "out2", log=lambda *_: None)["loop_ran"] is True


def test_a_recording_whose_yaw_wraps_reads_its_true_error():
    """A recording made before the daemon's yaw was continuous, on a rig facing south: the attitude
    and the reference cross ±180° at different samples. Read as they are, the yaw error was 360° at
    each crossing; made continuous (and on the attitude's turn), it is the 0.5° it was."""
    from gspd.closedloop import metrics
    from gspd.report import Recording, Telemetry, as_run

    tel = Telemetry()
    for k in range(400):
        t = k * 0.02
        yaw = math.pi + math.radians(3.0) * math.sin(2 * math.pi * 0.3 * t)
        wrap = lambda a: (a + math.pi) % (2 * math.pi) - math.pi  # noqa: E731
        att, ref = wrap(yaw + math.radians(0.5)), wrap(yaw)
        tel.append({"t": t, "mode": "RUNNING", "attitude": [0.0, att, 0.0], "rate": [0.0] * 3, "reference": [0.0, ref, 0.0],
                    "base": [0.0, wrap(yaw + 0.1), 0.0], "command": [0.0] * 3, "pulse_us": [1500] * 3})
    rec = Recording("lab", tel, [], [], ["gspd/lab/telemetry"], received=[k * 0.02 for k in range(400)])
    run = as_run(rec)
    assert metrics(run, settle_s=0.0)["per_axis_tracking_rms"]["yaw"] == pytest.approx(0.5, abs=1e-6)
    assert abs(run.base[:, 1] - run.attitude[:, 1]).max() < 0.2
