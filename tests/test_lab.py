"""Lab tools: record a short HIL run to MCAP, read it back with the mcap library, report it."""

import json
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from gspd.monitor import render

from test_hil import Rig, free_port

pytestmark = pytest.mark.hil


def gspd(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "gspd", *args], capture_output=True, text=True, timeout=timeout)


RECORD_S = 12.0  # the recording's length; the stall is at 10 s of the rig's time, 2 s or more after it starts


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lab")
    port = free_port()
    r = Rig(tmp, scenario="[[base.sinusoid]]\naxis = 'roll'\namplitude_deg = 3.0\nfrequency_hz = 0.5\n"
                          '[[faults]]\nat = 10.0\nduration = 0.6\ndevice = "ahrs"\nkind = "stall"\n',
            config="decimation = 4\n[safe]\nrecover_s = 0.3\n")
    # the daemon listens, and the recorder connects, as on the lab PC (the daemon also reaches the
    # test's subscriber, which tells when it runs: the recorder starts then, however slow the machine)
    (tmp / "rig.toml").write_text((tmp / "rig.toml").read_text().replace('listen = ""', f'listen = "tcp/127.0.0.1:{port}"'))
    r.start()
    r.wait_mode("RUNNING", 45)
    out = tmp / "run.mcap"
    rec = gspd("record", "--out", str(out), "--rig", "hil", "--connect", f"tcp/127.0.0.1:{port}", "--duration", str(RECORD_S), timeout=60)
    mon = gspd("monitor", "--rig", "hil", "--connect", f"tcp/127.0.0.1:{port}", "--duration", "1.2", timeout=60)
    r.close()
    assert r.sim_time() < 60.0, "the rig stopped serving before the monitor ran"
    assert rec.returncode == 0, rec.stderr
    return out, rec, mon


def test_mcap_channels_schemas_and_counts(recording):
    out, rec, _ = recording
    with out.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"gspd/hil/telemetry", "gspd/hil/status", "gspd/hil/event", "gspd/hil/tf"}
        for topic, c in topics.items():
            schema = summary.schemas[c.schema_id]
            if topic.endswith("/tf"):  # the 3-D frames, as `gspd foxglove` serves them live
                assert c.message_encoding == "protobuf" and schema.name == "foxglove.FrameTransforms"
                continue
            assert c.message_encoding == "json"
            assert schema.encoding == "jsonschema" and json.loads(schema.data)["type"] == "object"
        counts = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
        tf = [m for _, ch, m in reader.iter_messages(topics=["gspd/hil/tf"])]
        seqs = [json.loads(m.data)["seq"] for _, _, m in reader.iter_messages(topics=["gspd/hil/telemetry"])]
    # decimation 4: every 4th tick, none lost between the daemon and the file (the stall's SAFE ticks
    # are published too); 50 a second over RECORD_S at 200 Hz, fewer where a slow machine misses ticks
    assert len(seqs) == counts["gspd/hil/telemetry"] and all(b - a == 4 for a, b in zip(seqs, seqs[1:]))
    assert 0.5 * 50 * RECORD_S < counts["gspd/hil/telemetry"] < 1.15 * 50 * RECORD_S
    assert counts["gspd/hil/status"] == pytest.approx(RECORD_S, abs=2)
    assert counts["gspd/hil/event"] >= 2  # the stall: SAFE and back
    assert counts["gspd/hil/tf"] == counts["gspd/hil/telemetry"]
    from foxglove.messages import FrameTransforms  # noqa: F401 - the SDK that wrote them
    assert tf and all(len(m.data) > 100 for m in tf[:5])  # four transforms each
    assert "telemetry" in rec.stdout


def test_report_renders_and_its_metrics_are_the_recordings(recording, tmp_path):
    out, _, _ = recording
    r = gspd("report", str(out), "--out", str(tmp_path / "rep"))
    assert r.returncode == 0, r.stderr
    rep = tmp_path / "rep"
    for png in ("attitude.png", "commands.png", "timing.png", "modes.png"):
        assert (rep / png).stat().st_size > 10_000
    summary = json.loads((rep / "summary.json").read_text())
    md = (rep / "summary.md").read_text()
    assert "tracking_rms" in md and "SAFE" in md
    # recompute from the MCAP messages directly
    with out.open("rb") as fh:
        tel = [json.loads(m.data) for _, c, m in make_reader(fh).iter_messages() if c.topic.endswith("/telemetry")]
    run = [m for m in tel if m["mode"] == "RUNNING"]
    err = np.degrees(np.array([m["error"] for m in run]))
    assert summary["metrics_while_running"]["tracking_rms"] == pytest.approx(float(np.sqrt(np.mean(err ** 2))), rel=1e-9)
    assert summary["metrics_while_running"]["tracking_max"] == pytest.approx(float(np.abs(err).max()), rel=1e-9)
    assert summary["telemetry_messages"] == len(tel)
    # the servos' moment and power from the gyro rates and the commanded angles' rate, the default [load]
    mw = summary["metrics_while_running"]
    assert 0 < mw["control_moment_rms"] < 1180 and mw["power_mean"] > 0  # mN·m, below the yaw servo's stall
    assert "control_moment_rms" in md
    # one clock: the plots' time axis is the telemetry's daemon time, the transitions' too
    assert summary["t_start_s"] == tel[0]["t"] and summary["t_end_s"] == tel[-1]["t"]
    assert all(summary["t_start_s"] - 1.0 <= e["t"] <= summary["t_end_s"] + 1.0 for e in summary["transitions"])
    assert all("base" in m for m in tel)  # the estimator's base, plotted beside the attitude


def test_a_recording_compared_with_itself_is_level_with_it(recording, tmp_path):
    """The daemon's own recording (its status names the configuration): two files of one run compare
    at 1.00, each stretch of RUNNING between the stall's SAFE a row of its own."""
    out, _, _ = recording
    r = gspd("report", str(out), str(out), "--out", str(tmp_path / "cmp"))
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    rows = {row["label"]: row for row in s["rows"]}
    assert s["rows"][0]["label"] == "run: pid" and "run-2: pid" in rows  # the rig runs the PID
    assert rows["run: pid"]["tracking_rms_over_first"] == rows["run-2: pid"]["tracking_rms_over_first"] == 1.0
    assert rows["run: pid"]["duration_s"] >= 2.0 and rows["run: pid"]["tracking_rms"] > 0
    assert (tmp_path / "cmp" / "run" / "summary.md").exists() and (tmp_path / "cmp" / "run-2" / "summary.md").exists()


def test_monitor_shows_mode_axes_and_loop(recording):
    _, _, mon = recording
    assert mon.returncode == 0, mon.stderr
    assert "mode RUNNING" in mon.stdout and "pitch" in mon.stdout and "jitter p50" in mon.stdout


def test_render_without_data():
    assert "waiting" in render(None, None, [], "x")


def test_render_shows_how_close_the_loop_guard_is():
    status = {"mode": "RUNNING", "fault_names": [], "links": {"ahrs": "up", "servo": "up"}, "configuration": "idmpc/mixed",
              "guard": {"level": 0.42, "peak": 0.61, "bounds": {}}}
    assert "loop guard: 0.42 of its bound now, peak 0.61" in render(None, status, [], "x")
    assert "loop guard" not in render(None, {**status, "guard": None}, [], "x")
    assert "on the move bound" not in render(None, status, [], "x")
    moving = {**status, "guard": {**status["guard"], "moving": [True, False, True]}}
    assert "pitch, roll on the move bound" in render(None, moving, [], "x")


def test_render_says_why_a_link_is_down():
    why = ("hand-shake failed: /dev/ttyUSB0: no reply to firmware version (0xDF) within 0.5 s; it answers as an SSC-32 "
           "does (VER: 'SSC32-V2.50USB'): ahrs.port and servo.port look swapped (servo.port = /dev/ttyUSB1)")
    status = {"mode": "STARTING", "fault_names": ["ahrs_lost"], "links": {"ahrs": "down", "servo": "up"},
              "link_problems": {"ahrs": why, "servo": None}}
    shown = render(None, status, [], "x")
    assert f"!! ahrs link down: {why}" in shown and "servo link down" not in shown
    assert "link down" not in render(None, {**status, "link_problems": {"ahrs": None, "servo": None}}, [], "x")


def test_render_shows_what_an_overrun_measured():
    e = {"t": 5.4, "kind": "overrun", "compute_us": 1209, "jitter_us": 9820, "frame_wait_us": 741, "cpu_us": 992, "missed": 2}
    assert "event t=5.4s overrun: compute_us=1209, jitter_us=9820, missed=2" in render(None, None, [e], "lab")


def test_render_names_who_zenoh_refused():
    e = {"t": 3.0, "kind": "refused", "by": "access control", "reason": "not allowed to query (ingress)", "user": "viewer",
         "key": "gspd/lab/cmd/attitude", "interface": "lo", "count": 12}
    assert ("event t=3.0s refused: by=access control, reason=not allowed to query (ingress), user=viewer, "
            "key=gspd/lab/cmd/attitude, count=12") in render(None, None, [e], "lab")


def test_bad_recordings_are_named(tmp_path, recording):
    foreign = tmp_path / "foreign.mcap"
    foreign.write_bytes(b"PK\x03\x04 this is a zip, not an mcap" * 10)
    r = gspd("report", str(foreign), "--out", str(tmp_path / "a"))
    assert r.returncode == 65 and "not an MCAP file" in r.stderr
    good = recording[0].read_bytes()
    trunc = tmp_path / "trunc.mcap"
    trunc.write_bytes(good[: len(good) // 2])  # a recorder killed half way: what it had written is reported
    r = gspd("report", str(trunc), "--out", str(tmp_path / "b"))
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert "trunc.mcap: the file is cut off or damaged at byte" in r.stderr and "s of telemetry recorded before it" in r.stderr
    half = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert half["cut_off"] and 0.3 * RECORD_S < half["duration_s"] < 0.7 * RECORD_S, half["duration_s"]
    assert "**Incomplete:**" in (tmp_path / "b" / "summary.md").read_text()
    trunc.write_bytes(good[:400])  # cut before its first chunk: nothing to report
    r = gspd("report", str(trunc), "--out", str(tmp_path / "b2"))
    assert r.returncode == 65 and "no message before the damage" in r.stderr and "Traceback" not in r.stderr
    empty = tmp_path / "status-only.mcap"
    with empty.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("gspd.status", "jsonschema", b"{}")
        ch = w.register_channel("gspd/x/status", "json", sid)
        w.add_message(ch, log_time=1, data=b'{"v":1,"t":0,"mode":"RUNNING","faults":0}', publish_time=1)
        w.finish()
    r = gspd("report", str(empty), "--out", str(tmp_path / "c"))
    assert r.returncode == 65 and "no gspd telemetry" in r.stderr and "gspd/x/status" in r.stderr
    r = gspd("report", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "d"))
    assert r.returncode == 66 and "no such file" in r.stderr and not (tmp_path / "d").exists()  # nothing made for it


def test_render_shows_the_base_sway_and_its_events():
    status = {"mode": "RUNNING", "fault_names": [], "links": {"ahrs": "up", "servo": "up"}, "configuration": "pid",
              "sway": {"window_s": 4.0, "pitch": None, "yaw": None, "roll": None}}
    assert "base sway: measuring (4 of 10 s of base)" in render(None, status, [], "x")
    line = {"frequency_hz": 1.2, "amplitude_deg": 4.1, "share": 0.99, "dominant": True, "modelled_hz": 0.0}
    status["sway"] = {"window_s": 30.0, "pitch": line, "yaw": {**line, "dominant": False},
                      "roll": {**line, "frequency_hz": 0.8, "modelled_hz": 0.95}}
    out = render(None, status, [{"t": 11.0, "kind": "sway", "axis": "pitch", "advice": "estimator.sway_pitch_hz = 1.200 would model it"}], "x")
    assert "base sway: pitch 1.200 Hz 4.10° (not modelled) · roll 0.800 Hz 4.10° (modelled 0.95 Hz) (last 30 s)" in out, out
    assert "yaw 1.200" not in out and "sway: axis=pitch, advice=estimator.sway_pitch_hz = 1.200 would model it" in out, out


class _Payload:
    def __init__(self, payload: dict):
        self.data = json.dumps(payload).encode()

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:  # what zenoh hands the subscriber's callback
    def __init__(self, key: str, payload: dict):
        self.key_expr = key
        self.payload = _Payload(payload)


def test_a_live_view_decodes_the_newest_samples_only_and_keeps_a_bounded_history(monkeypatch):
    """`gspd monitor` reads the newest telemetry, status and events twice a second: it decodes those,
    not the run so far (at 200 Hz, 120 000 messages after ten minutes), and keeps `keep` per kind."""
    import gspd.telemetry as telemetry

    sub = object.__new__(telemetry.Subscriber)  # its bookkeeping, without a zenoh session
    sub._keep(500)
    for k in range(5000):
        sub._on(_Sample("gspd/r/telemetry", {"seq": k}))
        if k % 200 == 0:
            sub._on(_Sample("gspd/r/status", {"seq": k}))
        if k in (7, 9, 11, 4000):
            sub._on(_Sample("gspd/r/event", {"seq": k}))
    loads = []
    real = telemetry.json.loads
    monkeypatch.setattr(telemetry.json, "loads", lambda b: loads.append(1) or real(b))
    assert sub.latest("telemetry") == [{"seq": 4999}] and len(loads) == 1
    assert [m["seq"] for m in sub.latest("event", 3)] == [9, 11, 4000]  # oldest first, though 5000 telemetry came after
    assert sub.latest("status")[0]["seq"] == 4800 and sub.latest("nothing") == []
    assert [m["seq"] for m in sub.latest("telemetry", 3)] == [4997, 4998, 4999]
    assert len(sub.samples) == 500 and len(sub._kinds["telemetry"]) == 500 and len(sub.decoded("event")) == 4
    assert [m["seq"] for m in sub.decoded("telemetry")][:2] == [4500, 4501]


def test_a_recording_hung_up_is_closed_whole(tmp_path):
    """`gspd record` in an ssh session that drops gets SIGHUP: the MCAP is finished (summary and
    footer), as at SIGINT, not cut off mid-file."""
    import signal

    out = tmp_path / "hup.mcap"
    p = subprocess.Popen([sys.executable, "-m", "gspd", "record", "--out", str(out), "--rig", "nobody",
                          "--connect", "tcp/127.0.0.1:7999"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().startswith("recording rig 'nobody'")
        p.send_signal(signal.SIGHUP)
        assert p.wait(20) == 66, p.stderr.read()  # stopped by the hang-up; nothing came
    finally:
        if p.poll() is None:
            p.kill()
    with open(out, "rb") as f:
        assert make_reader(f).get_summary() is not None


def test_a_live_view_of_every_rig_shows_one_never_two_interleaved():
    """`gspd monitor` without --rig, two daemons publishing: the first heard is shown, the other named."""
    import gspd.telemetry as telemetry

    sub = object.__new__(telemetry.Subscriber)
    sub._keep(500)
    for k in range(100):
        sub._on(_Sample("gspd/east/telemetry", {"seq": k, "rig": "east"}))
        sub._on(_Sample("gspd/west/telemetry", {"seq": k, "rig": "west"}))
    sub._on(_Sample("gspd/west/event", {"t": 1.0, "kind": "transition"}))
    assert list(sub.heard) == ["east", "west"]
    assert [m["rig"] for m in sub.latest("telemetry", 3, "east")] == ["east"] * 3
    assert sub.latest("telemetry", 1)[0]["rig"] == "west" and sub.latest("event", 3, "east") == []
    out = render(None, None, [], "*", watched="east", others=["west"])
    assert out.startswith("gspd monitor — rig east (the first heard; also heard: west; --rig NAME to watch one)")
    assert render(None, None, [], "*", watched="east", others=[]).startswith("gspd monitor — rig east\n")


def test_a_live_view_of_a_daemon_that_went_silent_says_so_above_its_last_figures():
    """Killed, the daemon's last status would read RUNNING for as long as the monitor stayed open."""
    import gspd.telemetry as telemetry

    status = {"mode": "RUNNING", "fault_names": [], "links": {"ahrs": "up", "servo": "up"}, "configuration": "pid"}
    fresh = render(None, status, [], "lab", alive=["lab"], silent_s=0.4)
    assert "NOTHING FROM" not in fresh and "mode RUNNING" in fresh
    stalled = render(None, status, [], "lab", alive=["lab"], silent_s=7.2)
    assert stalled.splitlines()[1].startswith("!! NOTHING FROM LAB FOR 7 s: the daemon stalled or is unreachable"), stalled
    gone = render(None, status, [], "*", alive=[], watched="lab", others=[], silent_s=9.0)
    assert "!! NOTHING FROM LAB FOR 9 s: its daemon is gone (no liveliness token)" in gone
    sub = object.__new__(telemetry.Subscriber)
    sub._keep(10)
    assert sub.age("status") is None
    sub._on(_Sample("gspd/lab/status", {"mode": "RUNNING"}))
    assert 0 <= sub.age("status") < 1.0 and sub.age("status", "other") is None
