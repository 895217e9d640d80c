"""`gspd tune`: min–max tuning over the uncertainty set on the whole-loop model."""

import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from gspd.config import config_from_dict
from gspd.design import wholeloop as wl
from gspd.design.rig import design_rig
from gspd.design.tune import BEFORE, KNOBS, MAX_HINF, bumps_of, set_plants, tune
from sim.scenario import SCENARIO_DIR, load_scenario

pytestmark = pytest.mark.design
DETUNED = BEFORE  # the knobs before the tuning: unstable on most of the set's vertices
COMPARE = load_scenario(SCENARIO_DIR / "compare.toml")


def test_tune_walks_an_unstable_loop_into_one_stable_on_every_vertex():
    start = config_from_dict(DETUNED)
    K = design_rig(start).K
    assert not wl.check(start, K, samples=0)["set_stable"]
    res = tune(start, K, COMPARE, budget=40, objective_of="worst")
    assert math.isfinite(res.tuned_worst) and not math.isfinite(res.start_worst)
    assert set(res.tuned) == {f"{s}.{k}" for s, k, _, _ in KNOBS}
    assert all(lo <= res.tuned[f"{s}.{k}"] <= hi for s, k, lo, hi in KNOBS)
    # The fragment is a config, and the design made from it is the loop the search judged.
    frag = tomllib.loads(res.fragment())
    merged = {sec: {**DETUNED.get(sec, {}), **frag.get(sec, {})} for sec in set(DETUNED) | set(frag)}
    cfg = config_from_dict(merged)
    K2 = design_rig(cfg).K
    chk = wl.check(cfg, K2, samples=0)
    assert all(a["vertices_stable"] == a["vertices"] for a in chk["axes"].values()), chk["axes"]
    # Stable is not all: with the margin's 3 ms more delay no vertex passes more than MAX_HINF of the
    # base's motion (the lockstep rig's slow, late corners swung above it)
    c = wl.controllers(cfg, K2)[0]
    assert max(wl.disturbance_hinf(c, p) for p in set_plants(cfg, "pitch", 0.003)[8:]) <= MAX_HINF
    # Every rig of the set rejects the training disturbance: the worst vertex's error is well below
    # the disturbance itself (the error with no control: the sway's RMS, each bump's over its 2 s).
    t = np.arange(400) / 200.0
    bumps = [a * 0.5 * (1 - np.cos(np.pi * np.clip(t / r, 0, 1))) for a, r in bumps_of(COMPARE)]
    uncontrolled = math.sqrt(sum(a * a / 2 for _, a in res.sway) + sum(float(np.mean(b * b)) for b in bumps))
    assert res.tuned_nominal <= res.tuned_worst < 0.5 * uncontrolled, (res.tuned_worst, uncontrolled)


def test_the_pid_ratio_objective_scores_the_whole_motion_against_the_pid_and_keeps_the_set_stable():
    """The default objective: the training scenario's sway, vibration and bumps with the AHRS's noise,
    the double loop's error ÷ the tuned PID's on the nominal plant and every vertex, per axis. The
    knobs of before the last tuning (estimator 0.002, inner gain 0.362) are stable on every vertex
    but pass 37× the base's motion at the slow, lightly damped, late one (with the 3 ms margin):
    outside the bound. A short search walks them inside it, stable on every vertex."""
    from gspd.design.tune import _Ratio

    start = config_from_dict({"estimator": {"disturbance_accel": 0.002, "gyro_noise": 5.2e-4},
                              "mpc": {"q_error": 547.0, "q_integral": 68.9, "r_rate": 2.24}, "design": {"inner_gain": 0.362}})
    K = design_rig(config_from_dict({"design": {"inner_gain": 1.0}})).K
    ratio = _Ratio(start, COMPARE)
    assert [a[0] for a in ratio.axes] == [0, 1, 2] and all(len(a[3]) == 9 for a in ratio.axes)  # nominal + 8 vertices
    assert all(0.0 < q < np.radians(5.0) for a in ratio.axes for q in a[4])  # the PID's error on each plant, rad RMS
    res = tune(start, K, COMPARE, budget=14)
    assert res.objective == "pid-ratio" and "gyro_noise" in res.fragment()
    assert not math.isfinite(res.start_worst) and math.isfinite(res.tuned_worst)
    # a ratio, not radians (those would be under 0.05); 14 evaluations only walk into the bounds, the
    # first point inside them slower than the PID
    assert 0.3 < res.tuned_nominal < 3.0, res.tuned_nominal
    cfg = config_from_dict({sec: {k.split(".")[1]: v for k, v in res.tuned.items() if k.startswith(sec + ".")}
                            for sec in ("estimator", "mpc", "design")})
    K2 = design_rig(cfg).K
    chk = wl.check(cfg, K2, samples=0)
    assert all(a["vertices_stable"] == a["vertices"] for a in chk["axes"].values()), chk["axes"]
    c = wl.controllers(cfg, K2)[0]
    assert max(wl.disturbance_hinf(c, p) for p in set_plants(cfg, "pitch", 0.003)[8:]) <= MAX_HINF


@pytest.mark.cli
def test_a_loop_stable_everywhere_but_passing_too_much_base_motion_is_outside_the_bounds():
    """The defaults pass 12.2× the base's motion at the slow, late vertex with 3 ms more delay: inside
    the default bound. No loop passes less than all of the base's fastest motion (the error is the
    base's there), so at a bound of 1 no candidate is inside."""
    cfg = config_from_dict({})
    K = design_rig(config_from_dict({"design": {"inner_gain": 1.0}})).K
    assert math.isfinite(tune(cfg, K, COMPARE, budget=1).tuned_worst)
    res = tune(cfg, K, COMPARE, budget=4, max_hinf=1.0)
    assert not math.isfinite(res.start_worst) and not math.isfinite(res.tuned_worst)
    assert res.format(res.tuned_worst) == "unstable, or passing more base motion than the bound, somewhere"


def test_tune_takes_the_pure_hinf_loop_whose_k_leaves_the_inner_integral_alone():
    """design.kind = hinf: its K all but ignores the inner error integral, which then holds at
    1 − 5e-8 per tick, a mode that never moves the servo. The search bounds the modes that do
    (0.9986 at the defaults), so the H∞ loop is tunable; every mode is still below 1."""
    cfg = config_from_dict({"design": {"kind": "hinf"}})
    K = design_rig(config_from_dict({"design": {"kind": "hinf", "hinf_inner_gain": 1.0}})).K
    c = wl.controllers(cfg, design_rig(cfg).K)[0]
    p = wl.nominal_plant(cfg, "pitch")
    assert 1.0 - 1e-6 < wl.spectral_radius(c, p) < 1.0
    assert wl.radius_seen(c, p) < 0.999
    res = tune(cfg, K, COMPARE, budget=1)
    assert math.isfinite(res.start_worst) and res.start_worst < 2.0, res.start_worst  # a ratio to the PID


@pytest.mark.parametrize("args, needle", [(["--budget", "0"], "--budget"), (["--margin-ms", "-1"], "--margin-ms"),
                                         (["--max-hinf", "0.5"], "--max-hinf"), (["--max-hinf", "nan"], "--max-hinf")])
def test_tune_bad_arguments_are_one_line_errors(args, needle):
    p = subprocess.run([sys.executable, "-m", "gspd", "tune", *args], capture_output=True, text=True, timeout=120)
    assert p.returncode == 64 and needle in p.stderr and "Traceback" not in p.stderr


@pytest.mark.cli
def test_tune_refuses_a_scenario_with_no_sway(tmp_path):
    sc = tmp_path / "still.toml"
    sc.write_text('name = "still"\n')
    p = subprocess.run([sys.executable, "-m", "gspd", "tune", "--scenario", str(sc), "--budget", "2"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 64 and "base.sinusoid" in p.stderr and "Traceback" not in p.stderr


def test_the_pid_is_tuned_on_the_nominal_rig_and_stays_stable_on_the_set():
    """`gspd tune --pid`: no worse than its start on the training scenario, stable on every vertex;
    the unconstrained nominal optimum (ki ≈ 52/s, 0.50° on the nominal rig) is not."""
    from dataclasses import replace

    from gspd.baseline_tune import tune_pid
    from gspd.design.tune import STABLE_BELOW, set_plants

    start = config_from_dict({"pid": {"kp": 0.3, "ki": 10.0, "kd": 0.005}})  # the gains before the tuning
    res = tune_pid(start, COMPARE, budget=8, duration=6.0)
    assert res.tuned_rms <= res.start_rms < 100.0
    law = wl.pid_controller(start)
    plants = set_plants(start)
    assert all(wl.pid_spectral_radius(replace(law, **res.tuned), p) < STABLE_BELOW for p in plants)
    nominal_optimum = replace(law, kp=0.393, ki=52.35, kd=0.0346)
    assert sum(wl.pid_spectral_radius(nominal_optimum, p) >= 1.0 for p in wl.vertex_plants(start, "pitch")) >= 4
    from gspd.baseline_tune import nlpid_corners, nlpid_radius

    assert nlpid_radius(replace(law, **res.tuned), wl.nominal_plant(start, "pitch"), nlpid_corners(start["shaping"])) < STABLE_BELOW


def test_pid_gains_that_would_leave_the_nlpid_ringing_are_refused():
    """Gains `gspd tune --pid` once found for an identified rig (servos 7.2 Hz / ζ 0.65 and the
    narrow set `gspd identify` writes): the PID's loop is stable, the NLPID's is not once its shaping
    weights double kp and raise kd at a large error (it swung to 11.8° on rigs 2–5 % off nominal).
    The defaults hold both."""
    from dataclasses import replace

    from gspd.baseline_tune import nlpid_corners, nlpid_radius

    rig = config_from_dict({"servos": {a: {"natural_freq_hz": 7.2, "damping": 0.65} for a in ("pitch", "yaw", "roll")}})
    corners = nlpid_corners(rig["shaping"])
    assert max(t1 for t1, _ in corners) == pytest.approx(2.0, abs=1e-6) and max(t2 for _, t2 in corners) == pytest.approx(1.659, abs=1e-3)
    aggressive = replace(wl.pid_controller(rig), kp=0.411, ki=66.35, kd=0.03971)
    plant = wl.nominal_plant(rig, "pitch")
    assert wl.pid_spectral_radius(aggressive, plant) < 0.97
    assert nlpid_radius(aggressive, plant, corners) > 1.02
    defaults = config_from_dict({})
    assert nlpid_radius(wl.pid_controller(defaults), wl.nominal_plant(defaults, "pitch"), nlpid_corners(defaults["shaping"])) < 0.95


@pytest.mark.cli
def test_tune_pid_refuses_to_write_gains_the_nlpid_cannot_hold(tmp_path):
    """`gspd tune --pid` from those gains on that rig's narrow set, with no budget to move: the start is
    stable for the PID on the set but not for the NLPID, so it is scored unstable without a run, and
    nothing is written (exit 65)."""
    cfg = tmp_path / "narrow.toml"
    cfg.write_text("".join(f"[servos.{a}]\nnatural_freq_hz = 7.2\ndamping = 0.65\n" for a in ("pitch", "yaw", "roll"))
                   + "[pid]\nkp = 0.411\nki = 66.35\nkd = 0.03971\n[uncertainty]\nservo_freq_scale = [0.95, 1.05]\n"
                   "servo_damping = [0.6, 0.7]\nslew_scale = [0.95, 1.05]\nahrs_latency_s = [0.003, 0.005]\n"
                   "extra_delay_s = [0.0, 0.001]\nnoise_scale = [0.5, 1.5]\n")
    out = tmp_path / "pid.toml"
    p = subprocess.run([sys.executable, "-m", "gspd", "tune", "--pid", "--config", str(cfg), "--budget", "1", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 65 and "nothing written" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not out.exists()
