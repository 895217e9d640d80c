"""The daemon models the sway it measures (`estimator.sway_adopt`): when it proposes a frequency, what
verifies it, what the switch does to the loop, and the real daemon doing it over ptys."""

import math
import os
import time

import numpy as np
import pytest

from gspd.config import load_config
from gspd.daemon.swayadopt import ADOPT_S, Adoption, SwayAdopter, config_lines

CFG = load_config()


class Builds:
    """A stand-in for the daemon's check: records what it was asked, answers as told."""

    def __init__(self, ok=True, raises=None):
        self.asked, self.ok, self.raises = [], ok, raises

    def __call__(self, freqs):
        self.asked.append(freqs)
        if self.raises:
            raise self.raises
        return Adoption(freqs, self.ok, "held" if self.ok else "pitch: unstable on 2 of 8 vertices", 0.1)


def feed(adopter, w, seconds, t0=0.0, sway_hz=1.8, amplitude_deg=4.0, seed=0):
    """The daemon's order at 200 Hz: the base into the watch every tick; at each 1 Hz status the
    watch's update, then the adopter's take (a finished check) or consider (a settled line)."""
    rng = np.random.default_rng(seed)
    proposals, results, base = [], [], np.zeros(3)
    for k in range(int(seconds * 200)):
        t = t0 + k / 200
        base[0] = math.radians(amplitude_deg) * math.sin(2 * math.pi * sway_hz * t) + 2e-3 * rng.standard_normal()
        base[1] = 0.02 * rng.standard_normal()  # broadband: no line
        base[2] = 1e-4 * rng.standard_normal()
        w.add(t, base)
        if k % 200 == 199:
            w.update()
            if adopter._thread is not None:
                adopter._thread.join()
            done = adopter.take()
            if done is not None:
                results.append((t, done))
            else:
                f = adopter.consider(w.lines, w.span())
                if f is not None:
                    proposals.append((t, f))
    return proposals, results


def test_a_settled_line_is_proposed_once_and_a_refused_one_not_again_until_it_moves():
    from gspd.daemon.swaywatch import SwayWatch

    w, build = SwayWatch(200.0, (0.0, 0.0, 0.0)), Builds()
    a = SwayAdopter(build, (0.0, 0.0, 0.0))
    proposals, results = feed(a, w, ADOPT_S - 0.5)
    assert proposals == []  # a line is announced after 10 s; modelled only after ADOPT_S
    proposals, results = feed(a, w, 10.0, t0=ADOPT_S - 0.5)
    assert [f for _, f in proposals] == [(pytest.approx(1.8, abs=0.01), 0.0, 0.0)], proposals  # broadband yaw, still roll: none
    assert proposals[0][0] <= ADOPT_S + 4.0 and len(results) == 1 and results[0][1].ok
    assert a.modelled == proposals[0][1] and build.asked == [proposals[0][1]]
    proposals, _ = feed(a, w, 20.0, t0=ADOPT_S + 9.5)
    assert proposals == []  # modelled: nothing new while the base sways as it did

    # refused: not asked again for the same line; asked again once the sway moves by more than 5 %
    w, build = SwayWatch(200.0, (0.0, 0.0, 0.0)), Builds(ok=False)
    a = SwayAdopter(build, (0.0, 0.0, 0.0))
    proposals, results = feed(a, w, 40.0)
    assert len(proposals) == 1 and len(results) == 1 and not results[0][1].ok and a.modelled == (0.0, 0.0, 0.0)
    proposals, _ = feed(a, w, 40.0, t0=40.0, sway_hz=2.0)
    assert [round(f[0], 1) for _, f in proposals] == [2.0], proposals
    assert len(build.asked) == 2

    # a check that raises is a refusal with its reason, and the daemon goes on
    w = SwayWatch(200.0, (0.0, 0.0, 0.0))
    a = SwayAdopter(Builds(raises=RuntimeError("no solver")), (0.0, 0.0, 0.0))
    _, results = feed(a, w, 30.0)
    assert len(results) == 1 and not results[0][1].ok and "RuntimeError: no solver" in results[0][1].reason

    # a model already within 5 % of the line: nothing to do
    w, build = SwayWatch(200.0, (1.75, 0.0, 0.0)), Builds()
    proposals, _ = feed(SwayAdopter(build, (1.75, 0.0, 0.0)), w, 40.0)
    assert proposals == [] and build.asked == []
    assert config_lines((1.8, 0.0, 0.9)) == "[estimator] sway_pitch_hz = 1.800 sway_roll_hz = 0.900"


@pytest.fixture(scope="module")
def artifacts(default_designs):
    return default_designs()  # CFG's: the defaults (tests/conftest.py)


@pytest.mark.design
def test_a_measured_sway_is_modelled_only_where_the_design_would_pass_it(artifacts):
    """The walker's lines (1.8 Hz pitch, 0.9 Hz roll) hold over the set; the same under a tighter
    disturbance bound than gspd tune's is refused, naming the axis and the bound."""
    from gspd.design.swaycheck import MAX_HINF, check_and_bound, verify_sway

    art = artifacts["mixed"]
    v = verify_sway(CFG, art, (1.8, 0.0, 0.9))
    assert v.ok, v.reason
    assert v.cfg["estimator"]["sway_pitch_hz"] == 1.8 and v.cfg["estimator"]["sway_roll_hz"] == 0.9
    assert v.cfg["estimator"]["sway_yaw_hz"] == 0.0 and CFG["estimator"]["sway_pitch_hz"] == 0.0  # the config is not changed
    assert 1.0 < v.hinf < MAX_HINF and "every vertex and 50 sampled rigs" in v.reason
    refused = verify_sway(CFG, art, (1.8, 0.0, 0.9), max_hinf=5.0)
    assert not refused.ok and refused.reason.startswith("pitch: passes") and "at most 5" in refused.reason, refused.reason
    v2, bounds = check_and_bound(CFG, art, (1.8, 0.0, 0.9), ["idmpc/mixed"])
    assert v2.ok and set(bounds) == {"idmpc/mixed"} and all(e > 0 for e in bounds["idmpc/mixed"].error)


@pytest.mark.design
def test_the_loop_that_adopts_the_walkers_sway_tracks_it_better_after_a_bumpless_switch(artifacts):
    """The lockstep rig on `make run`'s walker: the double loop without a sway model, and the same
    handing over at 25 s (when the daemon would have adopted) to the pipeline built with the lines
    it measured, and the PID. Over 40–60 s the adopted loop tracks at 0.59× the unmodelled one's
    error (0.455° against 0.765°) and 0.66× the PID's (0.694°), where it was 1.09× the PID's before
    the switch; the switch itself (the estimate, the inner loop's and the MPC's integral carried
    over) moves the platform no more than the walker's own motion does: peak error 2.49° in the
    2 s after it (2.82° before), the largest pulse step in the 0.5 s after it 8 µs (14 µs before)."""
    from gspd.closedloop import reference_of, run
    from gspd.control.pipeline import Pipeline
    from gspd.design.swaycheck import verify_sway
    from sim.scenario import SCENARIO_DIR, load_scenario

    sc = load_scenario(SCENARIO_DIR / "demo.toml")
    art = artifacts["mixed"]
    new = verify_sway(CFG, art, (1.8, 0.0, 0.9)).cfg
    plain = run(CFG, sc, Pipeline(CFG, "idmpc/mixed", art, reference=reference_of(sc)), 60.0)
    pid = run(CFG, sc, Pipeline(CFG, "pid", reference=reference_of(sc)), 60.0)
    adopted = run(CFG, sc, Pipeline(CFG, "idmpc/mixed", art, reference=reference_of(sc)), 60.0,
                  switch=(25.0, Pipeline(new, "idmpc/mixed", art, reference=reference_of(sc))))

    def rms(r, lo, hi):
        m = (r.t >= lo) & (r.t < hi)
        return math.degrees(float(np.sqrt(np.mean((r.attitude[m] - r.reference[m]) ** 2))))

    def peak(r, lo, hi):
        m = (r.t >= lo) & (r.t < hi)
        return math.degrees(float(np.abs(r.attitude[m] - r.reference[m]).max()))

    assert rms(adopted, 2.0, 25.0) == pytest.approx(rms(plain, 2.0, 25.0), rel=1e-9)  # the same run until the switch
    late = rms(adopted, 40.0, 60.0)
    assert late < 0.7 * rms(plain, 40.0, 60.0) and late < 0.75 * rms(pid, 40.0, 60.0), (late, rms(plain, 40.0, 60.0), rms(pid, 40.0, 60.0))
    assert rms(plain, 2.0, 25.0) > rms(pid, 2.0, 25.0)  # without the model the double loop loses to the PID on the walker
    assert peak(adopted, 25.0, 27.0) < 1.05 * peak(plain, 2.0, 25.0), (peak(adopted, 25.0, 27.0), peak(plain, 2.0, 25.0))
    steps = np.abs(np.diff(adopted.pulses, axis=0)).max(axis=1)
    assert steps[(adopted.t[1:] >= 25.0) & (adopted.t[1:] < 25.5)].max() <= steps[(adopted.t[1:] >= 5.0) & (adopted.t[1:] < 25.0)].max()
    assert np.all(np.isfinite(adopted.pulses)) and adopted.pulses.min() >= 500 and adopted.pulses.max() <= 2500


def test_a_status_right_after_a_hand_over_shows_the_base_the_sample_shows(artifacts):
    """The daemon's status can come between the hand-over and the new pipeline's first tick: its
    base (the sample less the modelled servo) was read against a sample of zeros then (`make run`
    printed the walker's 15° yaw turn as -0.07° for that one line)."""
    from gspd.control.pipeline import Pipeline

    art = artifacts["mixed"]
    old = Pipeline(CFG, "idmpc/mixed", art)
    angles, rates = np.radians([3.0, 15.0, -2.0]), np.zeros(3)
    old.start([1500] * 3, angles, rates)
    for _ in range(5):
        pulses = old.tick(angles, rates, True)
    new = Pipeline(CFG, "idmpc/mixed", art)
    new.take_over(old, pulses, angles, rates)
    np.testing.assert_allclose(new.base_observed(), angles - new.estimator.x[0::4], atol=1e-12)
    assert abs(math.degrees(new.base_observed()[1]) - 15.0) < 2.0  # the servo moved a little in 5 ticks


def _check_adoption(model: list, events: list, st: dict, tel: list) -> None:
    """The HIL adoption's claims, on what the subscriber received."""
    assert [e["state"] for e in model] == ["checking", "adopted"], (
        model, [e for e in events if e["kind"] in ("sway", "transition")], st.get("sway"), st.get("timing"))
    checking, adopted = model
    running = [e for e in events if e["kind"] == "transition" and e["to"] == "RUNNING" and e["t"] < checking["t"]][-1]
    assert checking["t"] - running["t"] >= ADOPT_S, (running["t"], checking["t"])
    f = adopted["frequencies_hz"]
    assert f[0] == pytest.approx(1.8, abs=0.02) and f[1] == 0.0 and f[2] == pytest.approx(0.9, abs=0.02), adopted
    assert f"sway_pitch_hz = {f[0]:.3f}" in adopted["config"] and "every vertex" in adopted["reason"], adopted
    assert st["sway_model_hz"] == f and st["mode"] == "RUNNING" and st["sway"]["pitch"]["modelled_hz"] == f[0], st
    assert not [e for e in events if e["kind"] == "transition" and e["t"] > running["t"]], events
    t = np.array([m["t"] for m in tel])
    pulses = np.array([m["pulse_us"] for m in tel], dtype=float)
    step = np.abs(np.diff(pulses, axis=0)).max(axis=1)
    at = (t[1:] >= adopted["t"] - 0.5) & (t[1:] <= adopted["t"] + 1.0)
    before = (t[1:] >= adopted["t"] - 10.0) & (t[1:] < adopted["t"] - 0.5)
    assert at.any() and step[at].max() <= max(1.5 * step[before].max(), 20.0), (step[at].max(), step[before].max())


@pytest.mark.hil
def test_the_running_daemon_adopts_the_walkers_sway_bumplessly(tmp_path):
    """The real daemon over ptys on `make run`'s walker, the double loop running, `sway_adopt` on:
    about ADOPT_S after RUNNING it says it is checking the lines it measured (1.8 Hz pitch, 0.9 Hz
    roll), a worker process verifies them over the set, and the loop switches to the model without
    leaving RUNNING, the status saying what it models; the pulses do not jump at the switch, and
    the daemon stops cleanly (exit 0, no traceback from the worker). Wall time, so the waits are
    generous; where the claims fail and the daemon itself found the machine too slow for its tick
    (SAFE on overruns, or overruns on 5 % of the ticks; CI's runner once), it skips saying so."""
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from test_hil import Rig, unless_starved

    demo = (Path(__file__).parent.parent / "sim/scenarios/demo.toml").read_text()
    # designed first (the sim serves from its start): ports and telemetry do not shape the design
    (tmp_path / "design.toml").write_text("[estimator]\nsway_adopt = true\n")
    p = subprocess.run([sys.executable, "-m", "gspd", "design", "--config", str(tmp_path / "design.toml"), "--out",
                        str(tmp_path / "c.json")], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    r = Rig(tmp_path, scenario=demo, config="[estimator]\nsway_adopt = true\n", configuration="idmpc/mixed",
            artifact=tmp_path / "c.json", sim_s=150.0)
    try:
        r.start()
        r.wait_mode("RUNNING", 60)  # the guard's bounds are designed at start: seconds on a slow machine
        end = time.monotonic() + ADOPT_S + 100.0  # a slow machine's SAFE spells restart the watch's window
        model = []
        while time.monotonic() < end and not any(e["state"] != "checking" for e in model):
            model = [e for e in r.sub.decoded("event") if e["kind"] == "sway_model"]
            assert r.daemon.poll() is None, r.daemon.stderr.read()
            time.sleep(0.2)
        time.sleep(2.5)  # two statuses after it
        events = r.sub.decoded("event")
        st = r.sub.latest("status")
        # the lockstep test above proves the switch in simulated time on a machine of any speed
        with unless_starved(r.sub):
            _check_adoption(model, events, st[-1] if st else {}, r.sub.decoded("telemetry"))
        r.daemon.send_signal(signal.SIGTERM)
        assert r.daemon.wait(10) == 0
        err = r.daemon.stderr.read()
        assert "Traceback" not in err, err[-2000:]
    finally:
        r.close()


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two CPUs")
def test_a_thread_the_control_thread_starts_leaves_its_cpu_and_priority():
    """The adopter's thread is started by the control thread and inherits its pinning (and its
    SCHED_FIFO where granted): leave_realtime moves it, and the worker it starts, off the ticks' CPU."""
    import threading

    from gspd import service

    seen = {}

    def control():
        os.sched_setaffinity(0, {0})  # what apply_realtime does with realtime.cpu = 0

        def background():
            seen["before"] = os.sched_getaffinity(0)
            seen["done"] = service.leave_realtime({"cpu": 0})
            seen["after"] = os.sched_getaffinity(0)

        t = threading.Thread(target=background)
        t.start()
        t.join()
        seen["control"] = os.sched_getaffinity(0)

    t = threading.Thread(target=control)
    t.start()
    t.join()
    assert seen["before"] == {0} and 0 not in seen["after"] and seen["after"], seen
    assert seen["control"] == {0}  # the control thread keeps its CPU


def test_a_line_is_settled_by_two_analyses_of_its_axis_not_by_one_read_twice():
    """The watch analyses one axis a status, so the same line is there for three statuses: it is one
    analysis. Two that disagree by more than 1 % are no settled line, however often they are read."""
    from gspd.sway import Sway

    a = SwayAdopter(Builds(), (0.0, 0.0, 0.0))
    one = Sway(1.80, math.radians(4.0), 0.9, 0.03)
    other = Sway(1.85, math.radians(4.0), 0.9, 0.03)
    assert a.consider([one, None, None], ADOPT_S) is None
    assert a.consider([one, None, None], ADOPT_S) is None  # the same analysis, read again
    assert a.consider([other, None, None], ADOPT_S) is None  # 2.8 % off the one before
    again = Sway(1.851, math.radians(4.0), 0.9, 0.03)
    roll = Sway(0.90, math.radians(4.0), 0.9, 0.03)
    assert a.consider([again, None, roll], ADOPT_S) is None  # pitch settled, roll on its way: wait for it
    roll2 = Sway(0.901, math.radians(4.0), 0.9, 0.03)
    assert a.consider([again, None, roll2], ADOPT_S) == (1.851, 0.0, 0.901)  # both at once: one hand-over
    a._thread.join()
