"""The daemon's bookkeeping, without processes: timing statistics, event windows, fault names."""

import math

import numpy as np
from hypothesis import given, settings, strategies as st

from gspd.daemon import FAULTS, EventWindow, Timing, fault_names


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 60_000.0), min_size=1, max_size=3000), st.integers(10, 500))
def test_whole_run_percentiles_are_within_a_bin_of_numpy(values, window):
    t = Timing(window=window)
    for v in values:
        t.add(v, 2 * v, float("nan"))
    s = t.summary(whole=True)
    v = np.array(values)
    for q, key in ((50, "p50"), (99, "p99")):
        exact = np.percentile(v, q, method="inverted_cdf")
        got = s["jitter_us"][key]
        if exact < (Timing.BINS - 1) * Timing.BIN_US:  # the last bin holds everything beyond 50 ms
            assert exact <= got <= exact + Timing.BIN_US + 1e-9
    assert s["jitter_us"]["max"] == max(values) and s["compute_us"]["max"] == 2 * max(values)
    assert "latency_us" not in s  # no tick had a fresh frame
    recent = t.summary()
    assert recent["window"] == min(len(values), window)
    assert recent["jitter_us"]["max"] == max(values[-window:])


def test_timing_memory_is_fixed_however_long_the_run():
    t = Timing(window=100)
    before = sum(a.nbytes for a in (*t.recent.values(), *t.hist.values()))
    for k in range(10_000):
        t.add(k % 700, 300.0, 900.0)
    assert sum(a.nbytes for a in (*t.recent.values(), *t.hist.values())) == before
    assert t.summary()["compute_us"]["max"] == 300.0 and t.summary(whole=True)["latency_us"]["p50"] == 900.0 + Timing.BIN_US


def test_event_window_counts_the_last_second_and_survives_a_new_decoder():
    w = EventWindow(1.0)
    assert w.update(3, 0.0) == 3 and len(w) == 3
    assert w.update(5, 0.5) == 5
    assert w.update(5, 1.2) == 2  # the first three are older than a second
    w.reset(0)  # a re-made link: a new decoder counts from zero again
    assert w.update(1, 1.3) == 3
    assert w.update(1, 3.0) == 0


def test_fault_names_read_gspd_bits_not_the_shared_mavlink_ones():
    both = FAULTS["ahrs_stale"] | FAULTS["servo_lost"]
    assert fault_names(both) == ["ahrs_stale", "servo_lost"]
    assert fault_names(FAULTS["ahrs_stale"] & 0xFFFF) == []  # COMMS_ERROR alone names no gspd fault
    assert len({b & ~0xFFFF for b in FAULTS.values()}) == len(FAULTS)


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 250), st.floats(0.5, 10.0), st.floats(1.0, 80.0), st.floats(0.02, 0.5), st.floats(0.0, 0.5),
       st.floats(0.0, 0.5), st.floats(1.0, 50.0), st.integers(0, 2**31 - 1))
def test_the_loop_guard_per_tick_is_its_statistic_over_a_run(n, highpass, above, window, arm, settle, move_dps, seed):
    """What the daemon compares each tick (LoopGuard.update) is what the design takes its bounds from
    (window_levels over a whole run, gspd.design.guardbounds): the same band-pass, window and arming;
    and an axis is on its move bound while its reference moves faster than move_dps and settle_s after."""
    from gspd.daemon.loopguard import GuardBounds, LoopGuard, peak_levels, rates

    guard = {"highpass_hz": highpass, "lowpass_hz": min(highpass + above, 99.0), "window_s": window, "arm_s": arm,
             "max_error_deg": 180.0, "move_dps": move_dps}
    rng = np.random.default_rng(seed)
    err, corr = 0.05 * rng.standard_normal((n, 3)), np.cumsum(0.01 * rng.standard_normal((n, 3)), axis=0)
    ref_rate = np.radians(60.0) * rng.standard_normal((n, 3)) * (rng.random((n, 3)) < 0.05)
    settle_s = (settle, 0.5 * settle, 0.0)
    g = LoopGuard(guard, 0.005, GuardBounds((1e9,) * 3, (1e9,) * 3, "test", (2e9,) * 3, settle_s))
    seen, flags = np.zeros(6), np.zeros((n, 3), bool)
    for k in range(n):
        assert g.update(err[k], corr[k], ref_rate[k]) is None
        seen = np.maximum(seen, g.levels())
        flags[k] = [g.moving(i) for i in range(3)]
    want = peak_levels(np.column_stack([err, rates(corr, 0.005)]), guard, 0.005)
    assert np.allclose(seen, want, rtol=1e-7, atol=1e-12), (seen, want)
    fast = np.abs(ref_rate) > math.radians(move_dps)
    for i, s in enumerate(settle_s):
        last = [max([j for j in range(k + 1) if fast[j, i]], default=None) for k in range(n)]
        want = [lk is not None and k - lk <= round(s / 0.005) for k, lk in enumerate(last)]
        assert flags[:, i].tolist() == want, i


def test_the_loop_guard_judges_a_moving_loop_on_its_move_bounds_until_it_has_settled():
    """A burst in the correction the held rate bound trips on passes while the reference moves and
    for settle_s after, and trips once it has settled; a burst in the error trips moving or not."""
    from gspd.daemon.loopguard import GuardBounds, LoopGuard

    guard = {"highpass_hz": 3.0, "lowpass_hz": 12.0, "window_s": 0.25, "arm_s": 0.0, "max_error_deg": 180.0, "move_dps": 5.0}
    b = GuardBounds((0.02,) * 3, (0.5,) * 3, "test", (5.0,) * 3, (0.5, 0.5, 0.5))
    burst = 0.05 * np.sin(2 * np.pi * 6.0 * 0.005 * np.arange(100))  # 0.5 s at 6 Hz: 35 mrad RMS, its rate 1.3 rad/s RMS
    still, moving = (0.0, 0.0, 0.0), (np.radians(10.0), 0.0, 0.0)  # the pitch reference at 10 °/s

    def run(g, signal, rate_until):
        for k, x in enumerate(burst):
            e, c = ((x, 0.0, 0.0), (0.0,) * 3) if signal == "error" else ((0.0,) * 3, (x, 0.0, 0.0))
            if (why := g.update(e, c, moving if k * 0.005 < rate_until else still)) is not None:
                return why
        return None

    assert "correction rate" in run(LoopGuard(guard, 0.005, b), "correction", 0.0)
    assert run(LoopGuard(guard, 0.005, b), "correction", 0.3) is None  # moving until 0.3 s, settled 0.5 s later
    why = run(LoopGuard(guard, 0.005, b), "error", 0.5)
    assert why is not None and why.startswith("pitch oscillating: band-passed error") and "moving" not in why, why
    g = LoopGuard(guard, 0.005, b)
    for k in range(60):  # moving 0.1 s, then settling 0.5 s: past it the burst trips on the held bound
        g.update((0.0,) * 3, (0.0,) * 3, moving if k < 20 else still)
    assert g.moving(0) and not g.moving(1)
    why = run(g, "correction", 0.0)
    assert why is not None and "correction rate" in why and not g.moving(0)


def test_the_status_ratio_is_taken_against_the_base_the_samples_show():
    """The status's platform/base ratio (lockstep, demo scenario, the PID: no design). Against the
    estimator's smooth base d it read 101 % on pitch and yaw where the platform moved 63 % and 69 %
    as much as the true base (the demo's 1.8 Hz bob and tremor are what d leaves out; the daemon
    printed 115–169 % on pitch for the double loop, truly 80 %); against the sample less the
    modelled servo angle it reads 56 / 63 / 25 % against the true 63 / 69 / 25 %."""
    from gspd.closedloop import reference_of, run
    from gspd.config import load_config
    from gspd.control.pipeline import Pipeline
    from gspd.daemon.reporter import Stabilization
    from sim.scenario import SCENARIO_DIR, load_scenario

    cfg, sc = load_config(), load_scenario(SCENARIO_DIR / "demo.toml")
    pipe = Pipeline(cfg, "pid", reference=reference_of(sc))
    n = 1200  # the last 6 s of 8, at 200 Hz
    observed, smooth = Stabilization(n), Stabilization(n)
    tick = pipe.tick

    def watched(angles, rates, fresh):
        out = tick(angles, rates, fresh)
        observed.add(pipe.base_observed(), np.asarray(angles))
        smooth.add(pipe.base_estimate(), np.asarray(angles))
        return out

    pipe.tick = watched
    r = run(cfg, sc, pipe, 8.0)
    last = r.t > r.t[-1] - n / cfg["loop"]["rate_hz"]
    truth = r.attitude[last].std(axis=0) / r.base[last].std(axis=0)
    got, was = observed.ratios(), smooth.ratios()
    for i, a in enumerate(("pitch", "yaw", "roll")):
        assert abs(got[a] - truth[i]) < 0.1, (a, got[a], truth[i])
    assert was["pitch"] - truth[0] > 0.25, (was["pitch"], truth[0])  # what the status showed before


def test_telemetry_records_the_reference_the_tick_controlled_to():
    """During a move the record's reference and error are the tick's, not the next tick's: on the
    compare scenario's 15° pan (1 s) a tick moves the reference by up to 0.12°, which the record
    used to show one tick ahead (the generator called again at the advanced time)."""
    from gspd.closedloop import reference_of
    from gspd.config import load_config
    from gspd.control.pipeline import Pipeline
    from gspd.daemon.reporter import Reporter
    from sim.scenario import SCENARIO_DIR, load_scenario

    cfg, sc = load_config(), load_scenario(SCENARIO_DIR / "compare.toml")
    ref = reference_of(sc)
    p = Pipeline(cfg, "pid", reference=ref)
    p.start([1500, 1500, 1500], np.zeros(3), np.zeros(3))
    sent = []
    rep = Reporter(type("T", (), {"submit": lambda self, ch, payload: sent.append(payload)})(), lambda s: None, 1, False)
    angles = np.zeros(3)
    while p.t < 6.5:  # mid-pan
        t_tick = p.t
        p.tick(angles, np.zeros(3), True)
    rep.record(t_tick, "RUNNING", 0, True, angles, np.zeros(3), p, [1500] * 3, 0.0, 0.0)
    tick_ref = ref.horizon(np.array([t_tick]))[0][:, 0]
    next_ref = ref.horizon(np.array([p.t]))[0][:, 0]
    assert abs(np.degrees(next_ref[1] - tick_ref[1])) > 0.1  # the case: the pan moves it per tick
    assert np.allclose(sent[-1]["reference"], tick_ref, atol=1e-12)
    assert np.allclose(sent[-1]["error"], angles - tick_ref, atol=1e-12)


def test_the_daemons_log_lines_stay_whole_when_threads_log_at_once():
    """The device threads, the reporter and the loop share stderr (the journal reads it by lines):
    each line is written whole, never another thread's text before its newline. Measured on a pipe,
    as systemd gives it: print's text and newline, written apart, broke 66 of 1600 such lines."""
    import re
    import subprocess
    import sys

    code = ("import sys, threading\n"
            "from gspd.daemon.core import stderr_line\n"
            "sys.setswitchinterval(1e-6)\n"  # switch threads as often as the interpreter can
            "ts = [threading.Thread(target=lambda k=k: [stderr_line(f'gspd: thread {k}: line {i} ' + 'x' * 200)\n"
            "                                           for i in range(400)]) for k in range(4)]\n"
            "[t.start() for t in ts]; [t.join() for t in ts]\n")
    r = subprocess.run([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stderr.split("\n")
    assert lines[-1] == "" and len(lines) == 4 * 400 + 1
    broken = [ln for ln in lines[:-1] if not re.fullmatch(r"gspd: thread \d: line \d+ x{200}", ln)]
    assert not broken, broken[:3]


def test_a_key_zenoh_refuses_leaves_telemetry_down_with_the_reason_not_a_dead_thread():
    """The config refuses such a rig name (rig.name); should one get through, the publisher thread
    says so in its state and keeps retrying, instead of dying with a traceback while the status says
    'connecting' forever."""
    import time

    from gspd.config import load_config
    from gspd.telemetry import Telemetry

    tel = dict(load_config(None)["telemetry"], mode="peer", listen="", connect="")
    states = []
    t = Telemetry("", tel, on_state=lambda state, detail: states.append((state, detail)))  # keys gspd//...
    t.RETRY_S = 0.05
    t.open()
    try:
        end = time.monotonic() + 20
        while not states and time.monotonic() < end:
            time.sleep(0.02)
        assert states and states[0][0] == "down" and "declaring gspd/" in states[0][1], states
        assert t._thread.is_alive()
    finally:
        t.close()


def test_a_rig_name_another_daemon_holds_is_not_published_or_commanded_until_it_is_free():
    """Two rigs configured from one file share rig.name: the second publishes nothing (a tool would
    mix the two, a command move both) and says why, until the first is gone."""
    import time

    import zenoh

    from gspd.config import load_config
    from gspd.telemetry import Subscriber, Telemetry, zenoh_config
    from test_hil import free_port

    port = free_port()
    tel = dict(load_config(None)["telemetry"], mode="peer", listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    first = zenoh.open(zenoh_config(tel))  # stands in for the first daemon: its token
    token = first.liveliness().declare_token("gspd/twin/alive")
    states = []
    own = free_port()  # the second daemon listens on its own port, where the tools reach it
    t = Telemetry("twin", dict(tel, listen=[f"tcp/127.0.0.1:{own}"], connect=[f"tcp/127.0.0.1:{port}"]),
                  on_state=lambda state, detail: states.append((state, detail)))
    t.RETRY_S = t.RETRY_MAX_S = 0.2
    sub = Subscriber("twin", connect=f"tcp/127.0.0.1:{own}")
    t.open()
    try:
        end = time.monotonic() + 20
        while not states and time.monotonic() < end:
            time.sleep(0.05)
        assert states and states[0][0] == "down" and "rig name 'twin' is held by another daemon" in states[0][1], states
        for _ in range(20):
            t.submit("status", {"mode": "RUNNING"})
            t.kick()
            time.sleep(0.05)
        assert not sub.latest("status")  # nothing under the other's name
        token.undeclare()
        end = time.monotonic() + 20
        while states[-1][0] != "up" and time.monotonic() < end:
            time.sleep(0.05)
        assert states[-1][0] == "up", states
        end = time.monotonic() + 10
        while not sub.latest("status") and time.monotonic() < end:
            t.submit("status", {"mode": "RUNNING"})
            t.kick()
            time.sleep(0.1)
        assert sub.latest("status"), "published once the name was free"
    finally:
        t.close()
        sub.close()
        first.close()


def test_two_daemons_of_one_rig_name_that_miss_each_others_alive_token_leave_one_publishing():
    """Two daemons that start together (a lab's PCs after a power cut, one config copied to both) can
    each ask for `alive` before the other has declared it. Here the first-started one asks while the
    later one is already up, and misses it: their claims settle it, the later one yields while up,
    and comes back once the first is gone."""
    import time

    import zenoh

    from gspd.config import load_config
    from gspd.telemetry import Subscriber, Telemetry, zenoh_config
    from test_hil import free_port

    port = free_port()
    tel = dict(load_config(None)["telemetry"], mode="peer", listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    hub = zenoh.open(zenoh_config(tel))  # the network both daemons reach
    states: dict[str, list] = {"first": [], "later": []}
    daemons = {}
    for who in ("first", "later"):  # constructed in this order: the first is the senior claim
        own = free_port()
        daemons[who] = Telemetry("twin", dict(tel, listen=[f"tcp/127.0.0.1:{own}"], connect=[f"tcp/127.0.0.1:{port}"]),
                                 on_state=lambda state, detail, who=who: states[who].append((state, detail)))
        daemons[who].RETRY_S = daemons[who].RETRY_MAX_S = 0.2
    first, later = daemons["first"], daemons["later"]
    first._held_elsewhere = lambda session: False  # it asked before the later one's token reached it
    sub = Subscriber("twin", connect=f"tcp/127.0.0.1:{port}")

    def publishers(seconds: float) -> set:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for who, d in daemons.items():
                d.submit("status", {"who": who})
                d.kick()
            time.sleep(0.05)
        return {s["who"] for s in sub.latest("status", 10)}

    def wait(who: str, state: str) -> None:
        end = time.monotonic() + 20
        while not (states[who] and states[who][-1][0] == state) and time.monotonic() < end:
            time.sleep(0.05)
        assert states[who] and states[who][-1][0] == state, states

    later.open()
    try:
        wait("later", "up")
        first.open()
        wait("first", "up")
        wait("later", "down")
        assert "rig name 'twin' is held by another daemon" in states["later"][-1][1]
        assert [s for s, _ in states["first"]] == ["up"]  # the senior claim never yields to a later one
        assert publishers(1.5) == {"first"}
        first.close()
        wait("later", "up")
        assert publishers(1.5) == {"later"}
    finally:
        first.close()
        later.close()
        sub.close()
        hub.close()


def test_a_daemon_stopped_while_its_telemetry_waits_for_rival_claims_leaves_no_session_open():
    """A new session waits up to Telemetry.CLAIM_S for an earlier claim of its rig name; a daemon
    stopped meanwhile (a short `gspd run --duration`) must not go on to declare and keep a session
    nobody closes (an unclosed zenoh session can hang interpreter exit)."""
    import time

    import zenoh

    from gspd.config import load_config
    from gspd.telemetry import Telemetry, zenoh_config
    from test_hil import free_port

    port = free_port()
    tel = dict(load_config(None)["telemetry"], mode="peer", listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    hub = zenoh.open(zenoh_config(tel))
    t = Telemetry("quick", dict(tel, listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[f"tcp/127.0.0.1:{port}"]))
    t.CLAIM_S = 5.0  # longer than close()'s join: only a wait that sees the stop ends in time
    try:
        t.open()
        time.sleep(0.3)  # the session is open, its claim declared, the wait under way
        t.close()
        assert not t._thread.is_alive() and t._session is None and t.state != "up"
    finally:
        t.close()
        hub.close()


def test_a_serial_port_that_will_not_open_says_what_to_do_about_it(tmp_path):
    """A port held by another program (pyserial's exclusive lock: 'Resource temporarily unavailable'),
    one missing, one the daemon's user may not open: each named with what it means on a lab PC."""
    import errno
    import fcntl
    import os
    import pty

    from gspd.io.ports import Port, _os_words

    master, slave = pty.openpty()
    path = os.ttyname(slave)
    held = os.open(path, os.O_RDWR | os.O_NOCTTY)
    fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a serial terminal or a second daemon holds it
    try:
        p = Port(path, 115200)
        assert not p.try_open(0.0)
        assert "another program holds it" in p.last_error and f"fuser -v {path}" in p.last_error, p.last_error
        gone = Port(str(tmp_path / "gspd-imu"), 115200)
        assert not gone.try_open(0.0) and "unplugged, or the udev rule" in gone.last_error
        denied = _os_words(PermissionError(errno.EACCES, "Permission denied"), "/dev/gspd-ssc32")
        assert denied.startswith("[Errno 13] Permission denied: ") and "dialout group" in denied
        # a config's port that is no serial device: a file (pyserial's termios error carries no errno), a folder
        null = Port("/dev/null", 115200)
        assert not null.try_open(0.0) and "not a serial device" in null.last_error, null.last_error
        folder = Port(str(tmp_path), 115200)
        assert not folder.try_open(0.0) and "a folder, not a serial device" in folder.last_error, folder.last_error
    finally:
        os.close(held)
        os.close(slave)
        os.close(master)


def test_a_device_that_answers_nothing_is_named_with_its_port_and_baud():
    """A wrong port or a wrong baud answers nothing the decoder reads, nor the other device's probe:
    the journal line asks about both, naming the config key."""
    import os
    import pty

    from gspd.io.devices import AhrsLink
    from gspd.io.ports import Port

    master, slave = pty.openpty()
    lines = []
    link = AhrsLink(Port(os.ttyname(slave), 57600), 5000, False, lines.append)
    try:
        now = 0.0
        while not lines and now < 5.0:
            link.poll(now)
            now += 0.01
        assert lines and "hand-shake failed" in lines[0] and "no reply to" in lines[0], lines
        assert "(is this the ahrs's port, at ahrs.baud = 57600? it does not answer as an SSC-32 either)" in lines[0], lines
    finally:
        link.port.lose(0.0)
        os.close(slave)
        os.close(master)


def test_a_taken_listen_port_names_who_holds_it(tmp_path, monkeypatch):
    """A zenoh router (zenohd) on the lab PC holds tcp/7447, where `make run`'s daemon listens: the
    line names it and how to publish through it; another process is named with its pid. Read off
    Linux's /proc (here a copy of its shape): the listening socket's inode, then the process that
    holds it."""
    import os

    from gspd import telemetry

    proc = tmp_path / "proc"
    (proc / "net").mkdir(parents=True)
    head = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode\n"
    (proc / "net" / "tcp").write_text(head + "   0: 0100007F:1D17 00000000:0000 0A 00000000:00000000 00:00000000 00000000"
                                             "     0        0 424242 1 0000000000000000 100 0 0 10 0\n")
    (proc / "net" / "tcp6").write_text(head)
    fd = proc / "4321" / "fd"
    fd.mkdir(parents=True)
    os.symlink("socket:[424242]", fd / "7")
    (proc / "4321" / "comm").write_text("zenohd\n")
    (proc / "self").mkdir()
    assert telemetry.port_holder("tcp/127.0.0.1:7447", proc) == (4321, "zenohd")
    assert telemetry.port_holder("tcp/127.0.0.1:7448", proc) is None
    assert telemetry.port_holder("unixsock-stream//tmp/z.sock", proc) is None
    monkeypatch.setattr(telemetry, "port_holder", lambda ep: (4321, "zenohd"))
    assert telemetry.who_holds("tcp/127.0.0.1:7447") == (
        'is already in use by zenohd (pid 4321), a zenoh router: publish through it (telemetry.mode = "client", '
        'telemetry.connect = "tcp/127.0.0.1:7447", telemetry.listen = "") or listen on another port')
    monkeypatch.setattr(telemetry, "port_holder", lambda ep: None)
    assert telemetry.who_holds("tcp/127.0.0.1:7447") == "is already in use (is another gspd running?)"
