"""Every bad input a lab engineer could type gets one line naming what is wrong, a distinct exit
code, no traceback and no hang."""

import json
import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.cli
GSPD = [sys.executable, "-m", "gspd"]


def gspd(*args, timeout=60):
    return subprocess.run([*GSPD, *map(str, args)], capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def afile(tmp_path):
    f = tmp_path / "a.file"
    f.write_text("x")
    return f


CASES = [
    # (arguments, exit code, words the one line must hold)
    (["config", "check"], 64, "give the config file once: gspd config check FILE (or --config FILE)"),
    (["config", "check", "{file}", "--config", "{tmp}/other.toml"], 64, "give the config file once"),
    (["record", "--out", "{tmp}/missing/x.mcap", "--duration", "1"], 73, "does not exist"),
    (["record", "--out", "{tmp}/x.mcap", "--connect", "foo:bar", "--duration", "1"], 64, "not a zenoh endpoint"),
    (["monitor", "--connect", "tcp/", "--duration", "1"], 64, "--connect"),
    (["design", "--out", "{tmp}/missing/c.json"], 73, "does not exist"),
    # a folder nobody may write in (even root may not create a file in /proc): refused before the work
    (["design", "--out", "/proc/gspd-c.json"], 73, "--out /proc/gspd-c.json: cannot write it"),
    (["record", "--out", "/proc/gspd-x.mcap", "--duration", "1"], 73, "--out /proc/gspd-x.mcap: cannot write it"),
    (["foxglove", "--layout", "/dev/full"], 74, "gspd foxglove: writing an output failed: No space left on device"),
    # a disk that fills while recording: one line saying what the file holds, EX_IOERR
    (["record", "--out", "/dev/full", "--connect", "tcp/127.0.0.1:1", "--duration", "3"], 74,
     "writing /dev/full failed after"),
    (["bench", "robust", "--samples", "1", "--plot", "/proc/gspd-r.png"], 73, "--plot /proc/gspd-r.png: cannot write it"),
    (["bench", "tick", "--workdir", "{file}"], 73, "is a file"),
    (["bench", "compare", "--workdir", "{tmp}/w", "--json", "{tmp}/missing/c.json"], 73, "does not exist"),
    (["sim", "--run-dir", "{file}", "--duration", "1"], 73, "is a file"),
    (["report", "{file}", "--out", "{file}"], 73, "is a file"),
    (["report", "{tmp}/none.mcap", "--out", "{tmp}/r"], 66, "no such file"),
    (["report", "{tmp}", "--out", "{tmp}/r"], 66, "is a folder; give its recordings"),
    (["run", "--config", "{tmp}/bad-endpoint.toml"], 78, "telemetry.connect"),
    (["config", "check", "{tmp}/bad-endpoint.toml"], 78, "telemetry.connect"),
    (["config", "check", "{tmp}/tls.toml"], 78, "telemetry.tls_ca_file"),
    (["bench", "pitch", "--amplitude", "100"], 64, "--amplitude"),
    (["bench", "pitch", "--rigs", "-1"], 64, "--rigs"),
    (["config", "check", "{tmp}/motion.toml"], 78, "guard.motion"),
    # a binary file where TOML belongs (a recording given as the scenario): named, not a UnicodeDecodeError
    (["bench", "compare", "--scenario", "{tmp}/binary.toml"], 78, "binary.toml: <file>: not a TOML text file (byte 0xb5 at 0"),
    (["config", "check", "{tmp}/binary.toml"], 78, "not a TOML text file"),
    (["config", "check", "{tmp}/binart.toml"], 78, "binary.toml: not a controller artifact (not JSON text"),
    (["cmd", "--rig", "x", "--password-file", "{tmp}/binary.toml", "neutral"], 64, "--password-file"),
    # a rig's name is one chunk of its zenoh keys: a '/' hid the daemon from `gspd monitor`, '' crashed its telemetry
    (["config", "check", "{tmp}/slash.toml"], 78, "rig.name: must be 1–64 letters"),
    # a bad line of the credentials file is named by its number: it may hold a password, and this is the journal
    (["config", "check", "{tmp}/creds.toml"], 78, "commands.credentials_file: {tmp}/creds.txt: line 2 is not user:password"),
    (["run", "--config", "{tmp}/blank.toml"], 78, "rig.name: must be 1–64 letters"),
    # a port left empty opened '.' for ever; one device named twice made the two links fight for it
    (["config", "check", "{tmp}/noport.toml"], 78, "ahrs.port: must be a serial device path (e.g. /dev/gspd-imu), got ''"),
    (["run", "--config", "{tmp}/oneport.toml"], 78, "servo.port: names the device ahrs.port names"),
    (["cmd", "--rig", "lab/2", "neutral"], 64, "--rig: must be 1–64 letters"),
    (["monitor", "--rig", "lab*", "--duration", "1"], 64, "--rig: must be 1–64 letters"),
    (["run", "--config", "{tmp}/band.toml"], 78, "guard.lowpass_hz"),
    # the SSC-32U ships at 9600 baud, where a tick's string takes 23 ms: the strings queued, the servos
    # moved on commands seconds old (and seconds after the daemon stopped), and SAFE blamed the servos
    (["run", "--config", "{tmp}/slowline.toml"], 78, "servo.baud: 9600 carries the 22-byte group move of each tick in 22.9 ms, "
     "more than 80% of the loop's 5.0 ms period (loop.rate_hz = 200): the strings would queue and the servos act on commands "
     "ever later; set the SSC-32 to 115200 baud (the SSC-32U's baud button: both LEDs lit) and servo.baud = 115200, or "
     "loop.rate_hz at most 34"),
    (["config", "check", "{tmp}/fastloop.toml"], 78, "servo.baud: 115200 carries the 22-byte group move of each tick in 1.9 ms, "
     "more than 80% of the loop's 2.0 ms period (loop.rate_hz = 500): the strings would queue and the servos act on commands "
     "ever later; loop.rate_hz at most 418"),
    # numbers are refused while parsing, before a design or a session: NaN, negative, zero, too few
    (["run", "--config", "{tmp}/band.toml", "--duration", "-1"], 64, "--duration: must be more than 0, got -1"),
    (["sim", "--duration", "nan"], 64, "--duration: must be at least 0, got nan"),
    (["monitor", "--duration", "-1"], 64, "--duration"),
    (["record", "--out", "{tmp}/x.mcap", "--duration", "inf"], 64, "--duration"),
    (["cmd", "--rig", "x", "--timeout", "nan", "neutral"], 64, "--timeout"),
    # a command the daemon would deny is not sent: its own check (gspd.commands.parse) runs first
    (["cmd", "--rig", "x", "point", "--pitch", "nan"], 64, "--pitch: must be a finite number, got nan"),
    (["cmd", "--rig", "x", "follow", "--axis", "yaw", "--deadband", "-1"], 64, "not sent: deadband_deg must be in [0, 90]"),
    (["cmd", "--rig", "x", "point", "--quaternion", "0", "0", "0", "0"], 64, "not sent: quaternion must be a unit quaternion"),
    (["design", "--pareto", "{tmp}/p.png", "--pareto-points", "1"], 64, "--pareto-points: must be at least 2"),
    # checked before the rig is driven, not after its 19 s per axis
    (["identify", "--apply", "--scenario", "{tmp}/binary.toml", "--out", "{tmp}/i"], 64, "--apply needs --config"),
    (["bench", "tick", "--seconds", "1"], 64, "--seconds: must be at least 2"),
    (["bench", "compare", "--seeds", "0"], 64, "--seeds"),
    (["bench", "compare", "--duration", "nan"], 64, "--duration"),
    (["bench", "robust", "--duration", "0"], 64, "--duration: must be at least 2"),
    (["bench", "robust", "--seed", "-1"], 64, "--seed"),
    (["bench", "robust", "--samples", "x"], 64, "--samples: invalid int value"),
    (["bench", "tick", "--seconds", "ten"], 64, "--seconds: not a number: 'ten'"),
    # a live view that saw nothing says so and fails, as `gspd record` does (a script checks the daemon with it)
    (["monitor", "--rig", "x", "--connect", "tcp/127.0.0.1:7999", "--duration", "1"], 66, "nothing received from rig 'x'"),
]


@pytest.mark.parametrize("args,code,words", CASES, ids=[" ".join(c[0][:2]) + f" {c[1]}" for c in CASES])
def test_bad_input_is_one_line_with_its_code(tmp_path, afile, args, code, words):
    (tmp_path / "bad-endpoint.toml").write_text('[telemetry]\nconnect = ["tcp/127.0.0.1:7447", "foo:bar"]\n')
    (tmp_path / "tls.toml").write_text('[telemetry]\nlisten = "tls/localhost:7447"\n')  # TLS without its files
    (tmp_path / "motion.toml").write_text('[guard]\nmotion = "no-such-scenario.toml"\n')
    (tmp_path / "band.toml").write_text('[guard]\nhighpass_hz = 5.0\nlowpass_hz = 4.0\n')
    (tmp_path / "slowline.toml").write_text('[servo]\nbaud = 9600\n')
    (tmp_path / "fastloop.toml").write_text('[loop]\nrate_hz = 500.0\n')
    (tmp_path / "slash.toml").write_text('[rig]\nname = "lab/2"\n')
    (tmp_path / "binary.toml").write_bytes(b"\xb5!H<Y*\xb9\xa5 an MCAP's bytes")
    (tmp_path / "binart.toml").write_text(f'[controller]\nconfiguration = "idmpc/mixed"\nartifact = "{tmp_path / "binary.toml"}"\n')
    (tmp_path / "blank.toml").write_text('[rig]\nname = ""\n')
    (tmp_path / "noport.toml").write_text('[ahrs]\nport = ""\n')
    (tmp_path / "oneport.toml").write_text('[ahrs]\nport = "/dev/ttyUSB0"\n[servo]\nport = "/dev/../dev/ttyUSB0"\n')
    (tmp_path / "creds.txt").write_text("gspd:pw\noperator=s3cret\n")
    (tmp_path / "creds.toml").write_text(f'[commands]\nenabled = true\ncredentials_file = "{tmp_path / "creds.txt"}"\nusers = ["gspd"]\n')
    t0 = time.monotonic()
    r = gspd(*[a.format(tmp=tmp_path, file=afile) for a in args])
    assert r.returncode == code, (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and words.format(tmp=tmp_path) in lines[0], r.stderr
    assert "s3cret" not in r.stderr
    assert "Traceback" not in r.stderr
    assert time.monotonic() - t0 < 30  # refused before any work (a design, a zenoh session)


def test_config_check_refuses_what_run_refuses(tmp_path):
    """One loader: an artifact of the wrong kind fails `config check` too, not only `run`."""
    cfg = tmp_path / "k.toml"
    art = tmp_path / "c.json"
    cfg.write_text('[controller]\nartifact = "c.json"\nconfiguration = "mpc/hinf"\n')  # hinf wanted
    from gspd.config import load_config
    from gspd.design.artifact import FORMAT, VERSION

    fp = load_config(cfg).design_fingerprint()
    art.write_text(json.dumps({"format": FORMAT, "version": VERSION, "kind": "mixed", "fingerprint": fp, "dt": 0.005,
                               "K": {"A": [[0.0]], "B": [[0.0] * 9], "C": [[0.0]] * 3, "D": [[0.0] * 9] * 3}}))
    for args in (["config", "check", cfg], ["run", "--config", cfg, "--duration", "1"]):
        r = gspd(*args)
        assert r.returncode == 78 and "needs a 'hinf' artifact" in r.stderr, (args, r.stderr)


def test_run_refuses_a_double_loop_retuned_after_its_design(tmp_path):
    """The estimator and MPC knobs are not in the design's fingerprint, but its whole-loop check read
    them: a loop retuned after its design is refused at start, naming the keys, and `gspd design`
    refuses the retuned loop, unstable on its own plant."""
    (tmp_path / "ok.toml").write_text('[controller]\nartifact = "c.json"\n[telemetry]\nmode = "off"\n')
    r = gspd("design", "--config", tmp_path / "ok.toml", "--out", tmp_path / "c.json", timeout=300)
    assert r.returncode == 0, r.stderr
    r = gspd("config", "check", tmp_path / "ok.toml")
    assert r.returncode == 0 and "c.json: whole double loop verified stable on its plant and the uncertainty set (pitch 8/8 " \
        "vertices and 50/50 sampled rigs, yaw 8/8" in r.stdout, r.stdout
    (tmp_path / "bad.toml").write_text('[controller]\nartifact = "c.json"\n[telemetry]\nmode = "off"\n'
                                       '[estimator]\ndisturbance_accel = 5.0\n[mpc]\nq_error = 5e4\n')
    for args in (["run", "--config", tmp_path / "bad.toml", "--duration", "1"], ["config", "check", tmp_path / "bad.toml"]):
        r = gspd(*args)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 78 and len(lines) == 1 and "run `gspd design` again" in lines[0], r.stderr
        assert "estimator.disturbance_accel" in lines[0] and "mpc.q_error" in lines[0], lines[0]
    r = gspd("design", "--config", tmp_path / "bad.toml", "--out", tmp_path / "c.json", timeout=300)
    assert r.returncode == 65 and "unstable on the config's own plant" in r.stderr.strip().splitlines()[-1], r.stderr


def test_a_recording_that_received_nothing_says_so_and_fails(tmp_path):
    r = gspd("record", "--out", tmp_path / "x.mcap", "--connect", "tcp/127.0.0.1:1", "--duration", "1.5")
    assert r.returncode == 66 and "nothing received" in r.stderr and "rig '*'" in r.stderr, r.stderr


def test_a_recording_is_never_written_over_unless_asked(tmp_path):
    """`gspd record --out run.mcap` again from the shell's history: the last run is kept."""
    from mcap.writer import Writer

    run = tmp_path / "run.mcap"
    with run.open("wb") as fh:
        w = Writer(fh)
        w.start()
        ch = w.register_channel("gspd/lab/telemetry", "json", w.register_schema("s", "jsonschema", b"{}"))
        w.add_message(ch, log_time=1, publish_time=1, data=b"{}")
        w.finish()
    kept = run.read_bytes()
    r = gspd("record", "--out", run, "--connect", "tcp/127.0.0.1:1", "--duration", "1")
    assert r.returncode == 73 and "holds a recording already; give another name, or --overwrite" in r.stderr
    assert run.read_bytes() == kept
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(kept[:-30])  # a recorder killed: may be all that is left of a run, kept too
    assert gspd("record", "--out", cut, "--connect", "tcp/127.0.0.1:1", "--duration", "1").returncode == 73
    empty = tmp_path / "empty.mcap"  # a recording that got nothing is no run to keep
    assert gspd("record", "--out", empty, "--connect", "tcp/127.0.0.1:1", "--duration", "1").returncode == 66
    assert gspd("record", "--out", empty, "--connect", "tcp/127.0.0.1:1", "--duration", "1").returncode == 66
    from gspd.mcapfile import open_for_recording

    with open_for_recording(tmp_path / "live.mcap") as fh:  # another recorder writes it: refused, even --overwrite
        fh.write(kept)
        fh.flush()
        r = gspd("record", "--out", tmp_path / "live.mcap", "--connect", "tcp/127.0.0.1:1", "--duration", "1", "--overwrite")
        assert r.returncode == 73 and "another gspd record is writing it now" in r.stderr
        assert (tmp_path / "live.mcap").read_bytes() == kept
    r = gspd("record", "--out", run, "--connect", "tcp/127.0.0.1:1", "--duration", "1", "--overwrite")
    assert r.returncode == 66 and run.read_bytes() != kept


def test_record_stops_on_sigint(tmp_path):
    p = subprocess.Popen([*GSPD, "record", "--out", str(tmp_path / "x.mcap"), "--connect", "tcp/127.0.0.1:1"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    p.send_signal(signal.SIGINT)
    assert p.wait(10) == 66
    assert (tmp_path / "x.mcap").stat().st_size > 0  # a valid, empty recording


def test_version_and_help_show_defaults():
    assert gspd("--version").stdout.startswith("gspd ")
    h = gspd("bench", "compare", "--help").stdout
    assert "(default: 3)" in h and "(default: build/bench)" in h


ROBUST_CASES = [
    (["bench", "robust", "--samples", "0"], 64, "--samples must be at least 1"),
    (["bench", "robust", "--workers", "0", "--samples", "1"], 64, "--workers must be at least 1"),
    (["bench", "robust", "--config", "{tmp}/inverted.toml"], 78, "uncertainty.servo_damping: must be [min, max]"),
    (["bench", "robust", "--config", "{tmp}/outside.toml"], 78, "uncertainty.ahrs_latency_s"),
    (["bench", "robust", "--samples", "1", "--json", "{tmp}/missing/r.json"], 73, "does not exist"),
    (["bench", "robust", "--samples", "1", "--controllers", "{tmp}"], 64, "--controllers: "),
    (["bench", "robust", "--samples", "1", "--config", "{tmp}/infeasible.toml"], 65, "design failed: "),
]


@pytest.mark.parametrize("args,code,words", ROBUST_CASES, ids=[c[2][:24] for c in ROBUST_CASES])
def test_bench_robust_refuses_bad_campaigns_in_one_line(tmp_path, args, code, words):
    (tmp_path / "inverted.toml").write_text("[uncertainty]\nservo_damping = [1.0, 0.4]\n")
    (tmp_path / "outside.toml").write_text("[uncertainty]\nahrs_latency_s = [0.0, 5.0]\n")
    (tmp_path / "infeasible.toml").write_text("[design]\npole_radius_hz = 8.0\n")  # no mixed design keeps poles that slow
    r = gspd(*[a.format(tmp=tmp_path) for a in args], "--workdir", tmp_path / "w")
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == code and len(lines) == 1 and words in lines[0], r.stderr


def test_bench_pitch_refuses_no_workers_before_designing(tmp_path):
    """A count of 0 workers is said at once, not after the inner loops' design (it was, 6 s later)."""
    r = gspd("bench", "pitch", "--workers", "0", "--rigs", "1", "--workdir", tmp_path / "w")
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 64 and lines == ["gspd bench: --workers must be at least 1, got 0"], r.stderr
    assert "designing" not in r.stdout and not (tmp_path / "w").exists()


@pytest.mark.parametrize("script,args,words", [
    ("bench_daemon.py", ["--seconds", "nan"], "--seconds: must be at least 5"),
    ("bench_commands.py", ["--blocks", "0"], "--blocks: must be at least 1"),
    ("bench_foxglove.py", ["--rate", "0"], "--rate: must be at least 1"),
    ("bench_identify.py", ["--seeds", "0"], "--seeds: must be at least 1"),
])
def test_the_bench_scripts_refuse_bad_numbers_in_one_line(script, args, words):
    """The README's bench commands are typed by users too: gspd's argument checks, not a traceback
    (they raised ZeroDivisionError, StopIteration or IndexError, or hung on NaN)."""
    from pathlib import Path

    bench = Path(__file__).resolve().parent.parent / "bench"
    r = subprocess.run([sys.executable, str(bench / script), *args], capture_output=True, text=True, timeout=60)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 64 and len(lines) == 1 and words in lines[0], r.stderr


def test_an_output_path_is_probed_without_touching_what_is_there(tmp_path):
    """The check that an output can be written leaves an existing file's bytes and no new file behind."""
    import os
    from pathlib import Path

    from gspd.cli import UsageError, out_file

    kept = tmp_path / "kept.json"
    kept.write_text("the last design")
    assert out_file(kept, "--out") == kept and kept.read_text() == "the last design"
    new = tmp_path / "new.json"
    assert out_file(new, "--out") == new and not new.exists()
    with pytest.raises(UsageError) as exc:
        out_file("/proc/gspd-new.json", "--out")
    assert exc.value.code == 73 and "cannot write it" in str(exc.value)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)  # opening it to probe would wait for a reader: it is only asked
    assert out_file(fifo, "--out") == fifo and out_file("/dev/null", "--out") == Path("/dev/null")


def test_a_secured_daemon_with_stdout_closed_runs_and_says_it_cannot_read_zenohs_refusals(tmp_path):
    """The refusals are read from zenoh's log on fd 1 (gspd.daemon.zenohlog); a service started with
    fd 1 closed runs all the same, and one line says what it will not record."""
    import os

    (tmp_path / "creds.txt").write_text("gspd:pw\nop:pw2\n")
    (tmp_path / "sec.toml").write_text('[rig]\nname = "sec"\n[controller]\nconfiguration = "pid"\n[ahrs]\nport = "none-ahrs"\n'
                                       '[servo]\nport = "none-servo"\n[telemetry]\nlisten = "tcp/127.0.0.1:0"\n'
                                       '[commands]\nenabled = true\ncredentials_file = "creds.txt"\nusers = ["op"]\n')
    r = subprocess.run([*GSPD, "run", "--config", str(tmp_path / "sec.toml"), "--duration", "1.5"], stderr=subprocess.PIPE,
                       text=True, timeout=60, preexec_fn=lambda: os.close(1))
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert "gspd: zenoh's refusals will not be events: its log cannot be read (Bad file descriptor)" in r.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_a_command_stopped_by_a_signal_says_so_in_one_line(tmp_path, sig):
    """Ctrl-C, SIGTERM or a hang-up in the middle of a design: one line and 128 + the signal, no
    traceback, and no artifact half-written."""
    p = subprocess.Popen([*GSPD, "design", "--out", str(tmp_path / "c.json")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    while "gspd design:" not in p.stderr.readline():  # it has started designing
        assert p.poll() is None
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 128 + sig, err
    assert err.strip().splitlines()[-1] == f"gspd design: stopped by {signal.Signals(sig).name}" and "Traceback" not in err
    assert not (tmp_path / "c.json").exists()


def test_a_daemon_stopped_while_it_sets_up_exits_0(monkeypatch, capsys):
    """`systemctl stop` while `gspd run` still builds its pipelines and guard bounds: nothing was
    commanded, and the stop is what was asked for (exit 0, not a failed unit)."""
    from gspd import cli

    def setting_up(args):
        raise cli.Stopped(signal.SIGTERM)

    monkeypatch.setattr(cli, "_cmd_run", setting_up)
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        assert cli.main(["run", "--config", "gspd.toml"]) == 0
    finally:  # main's handlers would stay in this process
        for s, h in old.items():
            signal.signal(s, h)
    assert capsys.readouterr().err.strip() == "gspd: stopped by SIGTERM before the loop started; nothing was commanded"


def test_a_live_plot_without_a_display_is_one_line_before_any_session():
    """matplotlib falls back to a file-only backend without a display: a window that never opens."""
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = subprocess.run([*GSPD, "monitor", "--plot", "--duration", "1"], capture_output=True, text=True, timeout=60,
                       env=dict(env, MPLBACKEND="agg"))
    assert r.returncode == 69, r.stderr
    assert r.stderr.strip().splitlines() == ["gspd monitor: --plot needs a display: matplotlib has no window to draw in "
                                             "(backend agg; DISPLAY and WAYLAND_DISPLAY unset?); the text view works without it"]


def test_output_into_a_closed_pipe_is_no_traceback():
    """`gspd monitor | head -1`: once the reader is gone, gspd exits 141 quietly."""
    p = subprocess.run(f"{' '.join(map(str, GSPD))} monitor --connect tcp/127.0.0.1:1 --duration 4 | head -1 > /dev/null; "
                       "exit ${PIPESTATUS[0]}", shell=True, executable="/bin/bash", capture_output=True, text=True, timeout=60)
    assert "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr
    assert p.returncode == 141, (p.returncode, p.stderr)


@pytest.mark.parametrize("blocked, args, says", [
    ("distributed", ["bench", "robust", "--samples", "2", "--scheduler", "tcp://127.0.0.1:8786", "--no-progress"],
     "--scheduler needs dask.distributed: pip install 'gspd[cluster]'"),
    ("foxglove", ["foxglove", "--duration", "1"], "needs the foxglove-sdk: pip install 'gspd[foxglove]'"),
])
def test_an_optional_extra_not_installed_is_one_line_and_unavailable(blocked, args, says):
    """A plain `pip install` has neither the cluster nor the foxglove extra: asked for, each is one
    line naming the extra, exit 69 (README's table), before any work."""
    code = f"import sys; sys.modules[{blocked!r}] = None; from gspd.cli import main; sys.exit(main({args!r}))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 69 and says in r.stderr and "Traceback" not in r.stderr, (r.returncode, r.stderr)
