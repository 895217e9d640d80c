"""The whole-loop linear model: it mirrors the pipeline the daemon runs, and its verdicts agree with
the lockstep rig's closed loop."""

import dataclasses
import math

import numpy as np
import pytest

from gspd.closedloop import reference_of, run
from gspd.config import AXES, Config, config_from_dict, load_config
from gspd.control.pipeline import Pipeline
from gspd.design import wholeloop as wl
from gspd.robust import rig_scenario, stable
from sim.scenario import SCENARIO_DIR, load_scenario

pytestmark = pytest.mark.design
CFG = load_config()


@pytest.fixture(scope="module")
def artifacts(default_designs):
    return default_designs()  # CFG's: the defaults (tests/conftest.py)


class FloatLimits:
    """The limits without the 1 µs rounding, the range or the slew: the pipeline's linear regime."""

    def __init__(self, limits):
        self.inner = limits
        self.last = [0.0, 0.0, 0.0]
        self.cut = [0, 0, 0]
        self._u = [0.0, 0.0, 0.0]

    def apply(self, angles, out, t=None):
        for i in range(3):
            self._u[i] = float(angles[i])
            out[i] = int(round(self.inner.pulse_of(i, angles[i])))
        return out

    def realized(self, axis):
        return self._u[axis]


def pipeline_error(cfg: Config, art, plant: wl.AxisPlant, axis: int, w: np.ndarray, na=None, nr=None) -> np.ndarray:
    """The real Pipeline (plain MPC, solved tight) on the model's own discrete plant, base angle `w` on
    `axis`, the measured angle and rate off the true ones by `na` and `nr` (default none): the true error."""
    na = np.zeros(len(w)) if na is None else na
    nr = np.zeros(len(w)) if nr is None else nr
    pipe = Pipeline(cfg, "mpc/hinf", art)
    pipe.mpc.solver.update_settings(eps_abs=1e-10, eps_rel=1e-10, max_iter=200000)
    pipe.inner.fade_steps = 1
    pipe.limits = FloatLimits(pipe.limits)
    pipe.start([1500, 1500, 1500], np.zeros(3), np.zeros(3))
    Phi, G0, G1, m = wl._plant_discrete(plant, pipe.dt)
    x = np.zeros(2)
    buf = [0.0] * (m + 2)  # u_{k-1}, u_{k-2}, ...
    angles, rates, e = np.zeros(3), np.zeros(3), []
    prev = 0.0
    for k in range(len(w)):
        angles[axis] = plant.gain * x[0] + w[k] + na[k]
        rates[axis] = plant.gain * x[1] + (w[k] - prev) / pipe.dt + nr[k]
        e.append(plant.gain * x[0] + w[k])
        pipe.tick(angles, rates, True)
        pipe.after_send()
        u = pipe.u_real[axis]
        um = u if m == 0 else buf[m - 1]
        x = Phi @ x + G0 * um + G1 * buf[m]
        buf = [u] + buf[:-1]
        prev = w[k]
    return np.array(e)


def model_error(c: wl.Controller, plant: wl.AxisPlant, w: np.ndarray) -> np.ndarray:
    A, B, C, D, _ = wl.tick_maps(c, plant)
    s, e = np.zeros(A[0].shape[0]), []
    for k in range(len(w)):
        e.append(float(C[0] @ s + D[0, 0] * w[k]))
        s = A[k % len(A)] @ s + B[k % len(A)][:, 0] * w[k]
    return np.array(e)


def test_the_model_is_the_pipeline_in_its_linear_regime(artifacts):
    """Same plant, same base motion: the linear model's attitude error is the real pipeline's."""
    art = artifacts["hinf"]
    plant = wl.AxisPlant(7.0, 0.6, 0.019, 1.2)  # not the config's: the plant is the model's input
    t = np.arange(600) * (1.0 / CFG["loop"]["rate_hz"])
    w = 0.05 * np.sin(2 * math.pi * 1.2 * t) + 0.02 * np.sin(2 * math.pi * 3.1 * t + 0.5)
    c = wl.controllers(CFG, art, id_weights=False)[1]
    got, want = pipeline_error(CFG, art, plant, 1, w), model_error(c, plant, w)
    assert np.sqrt(np.mean((got - want) ** 2)) < 0.01 * np.sqrt(np.mean(want ** 2)), np.abs(got - want).max()


SWAY = config_from_dict({"estimator": {"sway_yaw_hz": 1.2}})  # the base's sway known on yaw


def test_the_model_is_the_pipeline_with_a_modelled_sway(artifacts):
    """The estimator's sway resonator and the MPC's prediction of it are in the model as they are in
    the pipeline; and the model shows what it is for: a base swaying at the modelled frequency is
    rejected by the internal model, far better than by the ramp the base is otherwise predicted as."""
    art = artifacts["hinf"]
    plant = wl.AxisPlant(7.0, 0.6, 0.019, 1.0)
    t = np.arange(600) * (1.0 / CFG["loop"]["rate_hz"])
    w = 0.05 * np.sin(2 * math.pi * 1.2 * t) + 0.02 * np.sin(2 * math.pi * 3.1 * t + 0.5)
    c = wl.controllers(SWAY, art, id_weights=False)[1]
    assert c.est.L.shape[0] == 6  # the resonator's two states
    got, want = pipeline_error(SWAY, art, plant, 1, w), model_error(c, plant, w)
    assert np.sqrt(np.mean((got - want) ** 2)) < 0.01 * np.sqrt(np.mean(want ** 2)), np.abs(got - want).max()
    t = np.arange(16000) * (1.0 / CFG["loop"]["rate_hz"])  # 80 s of a 1.2 Hz sway
    w = 0.07 * np.sin(2 * math.pi * 1.2 * t)
    late = t >= 60.0
    rms = lambda cfg: float(np.sqrt(np.mean(wl.response(wl.controllers(cfg, art, id_weights=False)[1], plant, w)[0][late] ** 2)))  # noqa: E731
    with_sway, ramp = rms(SWAY), rms(CFG)
    assert with_sway < 0.2 * ramp, (with_sway, ramp)  # 0.14× at 60–80 s, the resonator still converging (sway_noise 0.05)


def test_measurement_errors_enter_the_model_as_they_enter_the_pipeline(artifacts):
    """AHRS noise on the angle and the rate: the loop sees it, the platform's error is what it does with it."""
    art = artifacts["hinf"]
    plant = wl.AxisPlant(8.0, 0.7, 0.017, 1.0)
    rng = np.random.default_rng(3)
    n = 600
    w = 0.03 * np.sin(2 * math.pi * 0.9 * np.arange(n) / CFG["loop"]["rate_hz"])
    na, nr = math.radians(0.1) * rng.standard_normal(n), math.radians(3.0) * rng.standard_normal(n)
    c = wl.controllers(CFG, art, id_weights=False)[0]
    got = pipeline_error(CFG, art, plant, 0, w, na, nr)
    want = wl.response(c, plant, w, angle_error=na, rate_error=nr)[0]
    quiet = wl.response(c, plant, w)[0]
    assert np.sqrt(np.mean((got - want) ** 2)) < 0.01 * np.sqrt(np.mean(want ** 2)), np.abs(got - want).max()
    assert np.sqrt(np.mean((want - quiet) ** 2)) > 0.05 * np.sqrt(np.mean(want ** 2))  # the noise did count


def test_margins_are_where_the_loop_goes_unstable(artifacts):
    c = wl.controllers(CFG, artifacts["mixed"])[0]
    nom = wl.nominal_plant(CFG, "pitch")
    rep = wl.analyse(c, nom, "pitch")
    assert rep.stable and rep.delay_margin_s > 0.005
    down, up = rep.gain_margin
    assert 1.0 < up < 10.0 and down > 1.0
    at = lambda **kw: dataclasses.replace(nom, **kw)  # noqa: E731
    assert wl.stable(c, at(gain=up * 0.98)) and not wl.stable(c, at(gain=up * 1.02))
    dm = rep.delay_margin_s
    assert wl.stable(c, at(delay_s=nom.delay_s + dm - 0.0005)) and not wl.stable(c, at(delay_s=nom.delay_s + dm + 0.0005))


def rig(latency_s, freq_scale=1.0, damping=0.8):
    return {"servo_freq_scale": dict.fromkeys(AXES, freq_scale), "servo_damping": dict.fromkeys(AXES, damping),
            "slew_scale": dict.fromkeys(AXES, 1.0), "ahrs_latency_s": latency_s, "extra_delay_s": 0.0, "noise_scale": 1.0,
            "operating_pitch_deg": 0.0}


def test_verdicts_agree_with_the_lockstep_rig(artifacts):
    """Rigs the model calls clearly stable hold on the lockstep rig; rigs it calls clearly unstable swing."""
    c = wl.controllers(CFG, artifacts["mixed"])[0]
    base = load_scenario(SCENARIO_DIR / "compare.toml")
    fixed = wl.nominal_plant(CFG, "pitch").delay_s - CFG["ahrs"]["latency_s"]
    checked = {"stable": 0, "unstable": 0}
    for latency, fs, z in [(0.004, 1.0, 0.8), (0.0, 1.2, 0.9), (0.004, 1.45, 0.4), (0.016, 0.55, 0.4), (0.05, 1.0, 0.8),
                           (0.08, 1.0, 0.8), (0.1, 0.8, 0.6)]:  # the tuned loop swings only far outside the set
        p = wl.AxisPlant(CFG["servos"]["pitch"]["natural_freq_hz"] * fs, z, fixed + latency)
        rho = wl.spectral_radius(c, p)
        if rho < 1:
            if wl.delay_margin(c, p) < 0.003:
                continue  # too close to call for a nonlinear rig (the inner integral's mode sits at ρ ≈ 1 always)
        elif rho < 1.005:
            continue
        sc = rig_scenario(CFG, base, rig(latency, fs, z))
        r = run(CFG, sc, Pipeline(CFG, "mpc/mixed", artifacts["mixed"], reference=reference_of(sc)), 8.0)
        err = np.degrees(r.attitude - r.reference)[r.t >= 1.0]
        calm = stable(err) and float(np.sqrt(np.mean(err ** 2))) < 2.0
        assert calm == (rho < 1), (latency, fs, z, rho, float(np.sqrt(np.mean(err ** 2))))
        checked["stable" if rho < 1 else "unstable"] += 1
    assert checked["stable"] >= 1 and checked["unstable"] >= 1, checked


def test_the_set_check_reports_every_axis(artifacts):
    chk = wl.check(CFG, artifacts["mixed"], samples=5, seed=1)
    assert set(chk["axes"]) == set(AXES)
    for a in chk["axes"].values():
        assert a["vertices"] == 8  # the decoupler takes roll's 1/cos θ gain out of the set
        assert 0 <= a["sampled_stable"] <= 5
    coupled = config_from_dict({"controller": {"decouple": False}})
    assert wl.check(coupled, artifacts["mixed"], samples=1, seed=1)["axes"]["roll"]["vertices"] == 16
    lines = wl.describe(chk)
    assert len(lines) == 6 and all("whole loop" in ln or "uncertainty set" in ln for ln in lines)
    # the worst vertex is the one that passes the most base motion (every vertex's spectral radius is
    # the estimator's slow mode): with the defaults the slow, well-damped, late one, with its margin
    c = wl.controllers(CFG, artifacts["mixed"])[0]
    hs = [wl.disturbance_hinf(c, p) for p in wl.vertex_plants(CFG, "pitch")]
    w = chk["axes"]["pitch"]["worst_vertex"]
    assert w["disturbance_hinf"] == pytest.approx(max(hs)) and max(hs) > 3 * chk["axes"]["pitch"]["nominal"]["disturbance_hinf"]
    assert w["natural_freq_hz"] < CFG["servos"]["pitch"]["natural_freq_hz"] and 0.002 < w["delay_margin_s"] < 0.05
    assert f"disturbance H-inf {w['disturbance_hinf']:.3g}, delay margin" in lines[1]


def test_the_servos_turn_per_us_is_a_gain_of_the_set(artifacts):
    """uncertainty.servo_scale multiplies each vertex (a point: one, as before) and each sampled rig;
    past the worst vertex's gain margin (×1.19 with the defaults: the slow, lightly damped, late one)
    the check finds the set unstable."""
    c = wl.controllers(CFG, artifacts["mixed"])[0]
    worst = min(wl.gain_margin(c, p)[1] for p in wl.vertex_plants(CFG, "pitch"))
    assert 1.1 < worst < 1.3
    for hi, holds in ((0.98 * worst, True), (1.02 * worst, False)):
        cfg = config_from_dict({"uncertainty": {"servo_scale": [0.85, hi]}})
        verts = wl.vertex_plants(cfg, "pitch")
        assert len(verts) == 16 and {p.scale for p in verts} == {0.85, hi}
        chk = wl.check(cfg, artifacts["mixed"], samples=3, seed=1)["axes"]["pitch"]
        assert (chk["vertices_stable"] == chk["vertices"]) is holds, (hi, chk["vertices_stable"])
    assert all(p.scale == 1.0 for p in wl.sampled_plants(CFG, "pitch", 3, 1))
    cfg = config_from_dict({"uncertainty": {"servo_scale": [0.85, 1.15]}})
    assert all(0.85 <= p.scale <= 1.15 for p in wl.sampled_plants(cfg, "pitch", 5, 1))


@pytest.mark.cli
def test_design_refuses_a_loop_unstable_in_the_set_when_asked(tmp_path):
    """verify.require_set_stable (the default): exit 65, one line naming why, nothing written; without
    it the artifact is written with the check in its summary and a warning."""
    import json
    import subprocess
    import sys

    cfg = tmp_path / "strict.toml"
    detuned = "[estimator]\ndisturbance_accel = 0.1\ngyro_noise = 5.2e-4\n[design]\ninner_gain = 1.0\n"  # the knobs before `gspd tune`
    cfg.write_text(detuned + "[verify]\nsamples = 4\n")
    out = tmp_path / "c.json"
    p = subprocess.run([sys.executable, "-m", "gspd", "design", "--config", str(cfg), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 65, p.stderr
    assert "Traceback" not in p.stderr and not out.exists()
    assert "unstable in the uncertainty set" in p.stderr.strip().splitlines()[-1]
    assert "uncertainty set:" in p.stdout
    cfg.write_text(detuned + "[verify]\nsamples = 4\nrequire_set_stable = false\n")
    p = subprocess.run([sys.executable, "-m", "gspd", "design", "--config", str(cfg), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "warning: the whole double loop is unstable on part of the uncertainty set" in p.stderr
    whole = json.loads(out.read_text())["design"]["whole_loop"]
    assert not whole["set_stable"] and whole["nominal_stable"] and whole["samples"] == 4
