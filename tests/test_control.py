"""Runtime control: limits, shaping, MPC, estimator, inner loop, and every configuration in closed loop."""

import json
import math
import subprocess
import sys
import warnings

import numpy as np
import pytest
from hypothesis import given, strategies as st
from scipy.spatial.transform import Rotation

from gspd.closedloop import metrics, pulses_in_limits, reference_of, run
from gspd.config import AXES, config_from_dict, load_config, with_values
from gspd.control import shaping
from gspd.control.decoupler import Decoupler
from gspd.control.estimator import Estimator
from gspd.control.euler import rates_from_gyro
from gspd.control.inner import InnerLoop
from gspd.control.limits import Limits
from gspd.control.mpc import IDMPC, ND
from gspd.control.pipeline import CONFIGURATIONS, Pipeline
from gspd.model import coupling
from sim.plant import BASE_SEQ, GIMBAL_SEQ, euler_body_rates
from sim.scenario import SCENARIO_DIR, load_scenario, scenario_from_dict

pytestmark = pytest.mark.design  # LMI syntheses or closed loops on designed controllers

warnings.filterwarnings("ignore", message="Solution may be inaccurate")
CFG = load_config()


def no_sway(d_and_rate) -> np.ndarray:
    """The MPC's disturbance per axis [d, ḋ, h, ḣ] from [d, ḋ]: no modelled sway."""
    d = np.zeros((3, ND))
    d[:, :2] = d_and_rate
    return d


# ------------------------------------------------------------------------------------ limits

angles = st.floats(allow_nan=True, allow_infinity=True, width=64)


@given(st.lists(st.tuples(angles, angles, angles), min_size=1, max_size=60))
def test_limits_output_is_finite_in_range_and_slew_bounded(seq):
    lim = Limits(CFG)
    out = [0, 0, 0]
    prev = list(lim.last)
    for a in seq:
        lim.apply(a, out)
        for i in range(3):
            assert isinstance(out[i], int)
            assert lim.lo[i] <= out[i] <= lim.hi[i]
            assert abs(out[i] - prev[i]) <= lim.step[i] + 1  # +1: rounding to whole µs
        prev = list(out)


@given(st.lists(st.tuples(angles, angles, angles), min_size=1, max_size=60),
       st.lists(st.floats(0.0, 1e5), min_size=1, max_size=60))
def test_dithered_pulses_stay_in_range_and_average_to_the_command(seq, times):
    """The dither never leaves the pulse range, and it moves the pulse by exactly ±a off the
    undithered command (`last`, what `realized()` reports) wherever the range leaves room."""
    lim = Limits(CFG)
    out = [0, 0, 0]
    for a, t in zip(seq, times):
        lim.apply(a, out, t)
        for i in range(3):
            assert isinstance(out[i], int) and lim.lo[i] <= out[i] <= lim.hi[i]
            off = out[i] - lim.last[i]
            room = lim.lo[i] + lim.dither[i] <= lim.last[i] <= lim.hi[i] - lim.dither[i]
            assert abs(off) == lim.dither[i] if room else abs(off) <= lim.dither[i]


def test_the_dither_alternates_each_ssc32_frame_and_clears_the_dead_band():
    lim = Limits(CFG)
    frame, db = CFG["servo"]["frame_ms"] * 1e-3, CFG["servos"]["pitch"]["deadband_us"]
    seen = []
    for k in range(4):
        out = [0, 0, 0]
        lim.apply([0.0, 0.0, 0.0], out, (k + 0.5) * frame)
        seen.append(out[0])
    assert seen[0] == seen[2] and seen[1] == seen[3] and abs(seen[0] - seen[1]) > db
    assert sum(seen) == 4 * 1500
    off = Limits(with_values(CFG, {"controller.dither": False}))
    out = [0, 0, 0]
    off.apply([0.0, 0.0, 0.0], out, 0.5 * frame)
    assert out == [1500, 1500, 1500]


def test_limits_count_what_they_cut():
    lim = Limits(CFG)
    out = [0, 0, 0]
    lim.apply([math.nan, 10.0, 0.0], out)
    assert lim.stats.non_finite == 1 and lim.stats.slewed == 1 and out[0] == 1500
    for _ in range(200):
        lim.apply([0.0, 10.0, -10.0], out)
    assert out[1] == 2100 and out[2] == 900 and lim.stats.clamped > 0


# ------------------------------------------------------------------------------------ shaping


def test_shaping_weights_behave_as_the_paper_says():
    s = CFG["shaping"]
    t1_0, t2_0, t3_0 = shaping.weights(0.0, 0.0, s)
    assert (t1_0, t3_0) == (1.0, pytest.approx(1.0)) and t2_0 > 0
    t1_big, _, t3_big = shaping.weights(0.5, 0.0, s)
    assert t1_big > 1.9 and t3_big < 0.01  # proportional weight grows, integral action fades (anti-windup)
    _, t2_grow, _ = shaping.weights(0.05, 1.0, s)
    _, t2_shrink, _ = shaping.weights(0.05, -1.0, s)
    assert t2_grow > t2_shrink  # more damping while the error grows
    for e in np.linspace(-1, 1, 41):
        assert all(np.isfinite(shaping.weights(e, -e, s)))


# ------------------------------------------------------------------------------------ MPC


def _mpc(**over):
    cfg = config_from_dict({"mpc": over}) if over else CFG
    return IDMPC(cfg, Limits(cfg))


def test_mpc_matches_the_analytical_law_when_no_constraint_is_active():
    m = _mpc()
    x0 = np.zeros((3, 3))
    dist = no_sway([[0.03, 0.0], [0.0, 0.0], [-0.02, 0.05]])
    for _ in range(30):
        m.solve(x0, dist, np.zeros((3, m.N + 1)), np.zeros((3, m.N + 1)), [0.0, 0.0, 0.0])
    for a in range(3):
        assert np.allclose(m.analytic(a, x0[a], 0.0), m.u_plan[a], atol=2e-4)
    assert m.u_plan[0, 0] < 0 < m.u_plan[2, 0]  # the servos lean against the disturbance


def test_mpc_respects_travel_and_slew():
    m = _mpc()
    x0 = np.zeros((3, 3))
    dist = no_sway([[1.5, 0.0], [-1.5, 0.0], [0.0, 0.0]])  # more than the travel can cancel
    u_prev = [0.0, 0.0, 0.0]
    for _ in range(40):
        u = m.solve(x0, dist, np.zeros((3, m.N + 1)), np.zeros((3, m.N + 1)), u_prev)
        for a in range(3):
            assert m.umin[a] - 1e-3 <= u[a] <= m.umax[a] + 1e-3
            assert abs(u[a] - u_prev[a]) <= m.du[a] + 1e-3
        u_prev = list(u)
    assert m.stats.solved > 0


def test_mpc_falls_back_to_the_projected_law_and_counts_it():
    m = _mpc(max_iter=10)
    x0 = np.zeros((3, 3))
    u_prev = [0.0, 0.0, 0.0]
    for k in range(20):
        dist = no_sway([[0.3 * math.sin(k), 0.0], [0.2, 0.0], [-0.4, 0.0]])
        u = m.solve(x0, dist, np.zeros((3, m.N + 1)), np.zeros((3, m.N + 1)), u_prev)
        assert all(m.umin[a] <= u[a] <= m.umax[a] and abs(u[a] - u_prev[a]) <= m.du[a] + 1e-12 for a in range(3))
        u_prev = list(u)
    assert m.stats.fallbacks > 0 and m.stats.fallbacks + m.stats.solved == m.stats.solves


def test_a_starved_solver_fails_into_the_fallback_and_streaks_are_counted():
    m = _mpc()
    x0 = np.zeros((3, 3))
    z = np.zeros((3, m.N + 1))
    dist = no_sway([[0.2, 0.0], [0.1, 0.0], [-0.1, 0.0]])
    m.solve(x0, dist, z, z, [0, 0, 0])
    assert m.stats.fail_streak == 0
    m.starve(True)
    for k in range(5):
        m.solve(x0, dist * (1 + 0.1 * k), z, z, [0, 0, 0])
    assert m.stats.fail_streak == 5 and m.stats.fallbacks == 5
    m.starve(False)
    m.solve(x0, dist, z, z, [0, 0, 0])
    assert m.stats.fail_streak == 0 and m.stats.solved == 2


def test_id_weights_refactor_only_when_they_move():
    m = _mpc()
    x0 = np.zeros((3, 3))
    z = np.zeros((3, m.N + 1))
    for _ in range(20):
        m.solve(x0, no_sway(np.zeros((3, 2))), z, z, [0, 0, 0])
    assert m.stats.weight_updates == 0  # at e = 0 the weights stay at their initial values
    for _ in range(20):
        m.solve(x0, no_sway([[0.3, 0], [0, 0], [0, 0]]), z, z, [0, 0, 0])
    assert 1 <= m.stats.weight_updates <= 4  # re-evaluated every 5th solve only


# ------------------------------------------------------------------------------------ estimator


def test_estimator_rejects_what_is_not_physical_and_never_takes_nan_into_its_state():
    est = Estimator(CFG)
    u = np.zeros(3)
    for _ in range(50):
        est.step([0.1, 0.0, -0.1], [0.0, 0.0, 0.0], u, True)
    before = est.stats.rejected
    for bad_a, bad_r in (([math.nan, 0, 0], [0, 0, 0]), ([0, 0, 0], [math.inf, 0, 0]), ([4.0, 0, 0], [0, 0, 0]),
                         ([0.1, 0.0, 1.5], [0, 0, 0]), ([0, 0, 0], [100.0, 0, 0])):
        x = est.step(bad_a, bad_r, u, True)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(est.xi))
    assert est.stats.rejected == before + 5
    # the base attitude estimate converges to the measurement (servo at rest)
    assert est.x[2] == pytest.approx(0.1, abs=0.01) and est.x[10] == pytest.approx(-0.1, abs=0.01)


def test_an_estimate_the_samples_keep_disagreeing_with_restarts_from_them():
    """Sound samples, every one more than max_jump from the estimate for RESYNC_S: the estimate is
    what went wrong (a servo that did not move as commanded), so it restarts from the sample, where
    predicting alone it would never come back; a shorter disagreement (a glitch) is only rejected."""
    from gspd.control.estimator import RESYNC_S

    est = Estimator(CFG)
    u = np.zeros(3)
    for _ in range(50):
        est.step([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], u, True)
    far = [0.0, 0.0, math.radians(35.0)]  # the base rolled by 35° as the estimator sees it (the servo did not move)
    n = int(math.ceil(RESYNC_S * CFG["loop"]["rate_hz"]))
    for _ in range(n - 1):
        est.step(far, [0.0, 0.0, 0.0], u, True)
    assert est.stats.resyncs == 0 and not est.used and abs(est.x[10]) < math.radians(5.0)
    est.step([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], u, True)  # one that agrees: the count starts again
    for _ in range(n - 1):
        est.step(far, [0.0, 0.0, 0.0], u, True)
    assert est.stats.resyncs == 0
    est.step(far, [0.0, 0.0, 0.0], u, True)
    assert est.stats.resyncs == 1 and est.used and math.degrees(est.resync_gap[2]) > 20.0
    assert est.x[10] == pytest.approx(far[2], abs=1e-9)  # the base read from the sample, the servo where commanded
    for _ in range(20):
        est.step(far, [0.0, 0.0, 0.0], u, True)
    assert est.used and est.stats.resyncs == 1
    for _ in range(3 * n):  # values no sensor reports are never resynced to
        est.step([math.nan, 0.0, 0.0], [0.0, 0.0, 0.0], u, True)
    assert est.stats.resyncs == 1 and np.all(np.isfinite(est.xi))


def test_estimator_gains_are_computed_once_per_parameter_set():
    """A campaign builds a pipeline per run: the Riccati recursions run once per set of parameters."""
    a, b = Estimator(CFG), Estimator(CFG)
    assert a.filters[0] is b.filters[0] and a.filters[0] is a.filters[1]  # equal servos, one filter
    slower = Estimator(config_from_dict({"servos": {"roll": {"natural_freq_hz": 7.0}}}))
    assert slower.filters[2] is not a.filters[2] and slower.filters[0] is a.filters[0]
    assert not np.allclose(slower.filters[2].F, a.filters[2].F)  # the servo model inside


def test_hinf_estimator_is_built_from_the_same_code():
    est = Estimator(config_from_dict({"estimator": {"kind": "hinf", "kappa": 2.0}}))
    assert all(math.isfinite(g) for g in est.gamma)
    kal = Estimator(CFG)
    assert all(g == math.inf for g in kal.gamma)


# ------------------------------------------------------------------------------------ closed loop


@pytest.fixture(scope="module")
def artifacts(default_designs):
    return default_designs()  # CFG's: the defaults (tests/conftest.py)


def test_inner_loop_is_bumpless_and_holds_its_state_when_saturated(artifacts):
    """controller.antiwindup = "conditional": the states that would deepen a cut are held."""
    e = np.array([0.05, -0.02, 0.01])
    inner = InnerLoop(artifacts["mixed"], antiwindup="conditional")
    v0 = inner.step(e, np.zeros(3), np.zeros(3)).copy()
    full = InnerLoop(artifacts["mixed"], antiwindup="conditional")
    full.fade_steps = 1
    v_full = full.step(e, np.zeros(3), np.zeros(3))
    assert np.allclose(v0, v_full / inner.fade_steps)  # first tick of the fade-in
    for _ in range(5):
        inner.step(e, np.zeros(3), np.zeros(3))
    # the next state update, and which way it would push each output
    y = np.concatenate([e, np.zeros(3), inner.xi + inner.dt * e])
    push = inner.C @ (inner.A @ inner.x + inner.B @ y - inner.x)
    assert np.all(push != 0)
    deepening = np.sign(push)
    x_before, xi_before = inner.x.copy(), inner.xi.copy()
    inner.step(e, np.zeros(3), deepening)  # every output cut in the direction it is being pushed
    assert np.array_equal(inner.x, x_before) and np.array_equal(inner.xi, xi_before)
    assert inner.saturated_ticks == 1
    inner.step(e, np.zeros(3), -deepening)  # cut the other way: integration stops, the state moves on
    assert not np.array_equal(inner.x, x_before) and np.array_equal(inner.xi, xi_before)


def test_a_cut_axis_holds_its_own_inner_states_only(artifacts):
    """With the decoupler K is block-diagonal: a pitch servo at its stop holds pitch's states and
    integral, and yaw's and roll's loops run on as if nothing were cut (they froze with it before,
    and at 54° of pitch erred 2× the PID's)."""
    e = np.array([0.05, -0.02, 0.01])
    free, cut = InnerLoop(artifacts["mixed"], antiwindup="conditional"), InnerLoop(artifacts["mixed"], antiwindup="conditional")
    for _ in range(5):
        free.step(e, np.zeros(3), np.zeros(3))
        cut.step(e, np.zeros(3), np.zeros(3))
    y = np.concatenate([e, np.zeros(3), cut.xi + cut.dt * e])
    push = cut.C @ (cut.A @ cut.x + cut.B @ y - cut.x)
    pitch = cut._feeds[0]
    assert pitch.any() and not (pitch & cut._feeds[1]).any() and not (pitch & cut._feeds[2]).any()
    x_before, xi_before = cut.x.copy(), cut.xi.copy()
    free.step(e, np.zeros(3), np.zeros(3))
    cut.step(e, np.zeros(3), np.array([np.sign(push[0]), 0.0, 0.0]))
    assert np.array_equal(cut.x[pitch], x_before[pitch]) and cut.xi[0] == xi_before[0]
    assert np.array_equal(cut.x[~pitch], free.x[~pitch]) and np.array_equal(cut.xi[1:], free.xi[1:])


@pytest.mark.parametrize("kind", ["mixed", "hinf"])
def test_the_observer_antiwindup_is_stable_per_axis_and_needs_the_cut(artifacts, kind):
    """A − L·C of the observer form is stable (a Kalman gain, whatever K the design made), block-diagonal
    as K is with the decoupler; a cut tick without the cut is an error, not a silent no-op."""
    inner = InnerLoop(artifacts[kind])
    assert max(abs(np.linalg.eigvals(inner.A - inner.L @ inner.C))) < 1.0
    for i in range(3):
        assert not inner.L[~inner._feeds[i], i].any()  # axis i's cut corrects axis i's states only
    with pytest.raises(ValueError, match="needs the cut"):
        inner.step(np.zeros(3), np.zeros(3), np.array([-1.0, 0.0, 0.0]))


def test_the_loop_comes_off_a_travel_stop_the_base_sway_keeps_hitting(artifacts):
    """Pointed 40° down on slow servos (0.6×), the compare scenario's 10° move and the base's 4° pitch
    sway press the pitch servo on its 54° stop every cycle. Conditional, the pure H∞ K's slow modes
    held its output wound past the stop ≈ 0.2 s after the error had turned, and it overshot ≈ 5.7°
    leaving it (1.08° RMS, the PID 1.17°; 1.22° before the estimator started the base at rest rate);
    the observer form comes off at once (0.77°, H∞; 0.85°, mixed; peaks under 3°)."""
    from gspd.robust import rig_scenario

    sample = {"servo_freq_scale": dict.fromkeys(AXES, 0.6), "servo_damping": dict.fromkeys(AXES, 0.8),
              "slew_scale": dict.fromkeys(AXES, 1.0), "ahrs_latency_s": 0.004, "extra_delay_s": 0.0, "noise_scale": 1.0,
              "operating_pitch_deg": -40.0}
    sc = rig_scenario(CFG, load_scenario(SCENARIO_DIR / "compare.toml"), sample)

    def track(name, antiwindup="observer"):
        cfg = with_values(CFG, {"controller.antiwindup": antiwindup})
        r = run(cfg, sc, Pipeline(cfg, name, artifacts.get(name.split("/")[-1]), reference=reference_of(sc)), 10.0)
        assert pulses_in_limits(r, cfg) and r.pulses[:, 0].min() == cfg["servos"]["pitch"]["pulse_min_us"]  # on the stop
        pitch = np.degrees(np.abs(r.attitude[:, 0] - r.reference[:, 0]))[r.t > 3.0]
        return metrics(r)["tracking_rms"], pitch.max()

    pid, _ = track("pid")
    held, held_peak = track("mpc/hinf", "conditional")
    assert held_peak > 4.5, (held, held_peak, pid)  # what the test guards against
    for name in ("mpc/hinf", "idmpc/mixed"):
        rms, peak = track(name)
        assert rms < 0.85 * pid and rms < 0.9 * held and peak < 3.5, (name, rms, peak, held, pid)


@pytest.mark.parametrize("name", ["idmpc/mixed", "mpc/hinf", "pid"])
def test_a_target_past_the_servos_reach_does_not_wind_the_loop_up(artifacts, name):
    """Pitch asked for 64° down, past the servo's 54° (900 µs) for 3 s, then 30° down: the loop leaves
    the stop as soon as the target is back in reach and settles on it. The MPC's integral wound up
    there before (the QP's first move on its bound, or the command cut), and held the loop 1–2° off
    the new target for seconds."""
    sc = scenario_from_dict({"reference": {"step": [{"axis": "pitch", "at": 0.5, "amplitude_deg": -64.0, "rise_s": 0.5},
                                                    {"axis": "pitch", "at": 4.0, "amplitude_deg": 34.0, "rise_s": 0.5}]},
                             "duration": 6.0})
    art = artifacts[name.split("/")[1]] if "/" in name else None
    r = run(CFG, sc, Pipeline(CFG, name, art, reference=reference_of(sc)), 6.0)
    pitch = r.pulses[:, 0]
    assert pitch[(r.t > 2.0) & (r.t < 4.0)].min() == CFG["servos"]["pitch"]["pulse_min_us"]  # at its stop
    back = r.t[(r.t > 4.0) & (pitch > CFG["servos"]["pitch"]["pulse_min_us"] + 5)]
    assert back.size and back[0] < 4.3, back[:1]  # off the stop within 0.3 s of the move back
    err = np.degrees(np.abs(r.attitude[:, 0] - r.reference[:, 0]))
    assert err[r.t > 5.0].max() < 0.6  # 1.7° (mixed) and 2.0° (H∞) with the integral wound up


@pytest.mark.parametrize("name", ["idmpc/mixed", "mpc/hinf", "pid"])
def test_a_still_base_does_not_hunt_around_the_servos_dead_band(artifacts, name):
    """A still base, the default rig's 4 µs dead band: undithered, the integral action hunts around
    the position the servo will not take (a 3 Hz limit cycle, 0.15–0.2° RMS on the axis it catches);
    dithered, every axis sits within 0.09° (the AHRS noise and the dither's own 25 Hz ripple,
    0.05–0.07°; the PID's kd 0.0123 s carries more of the noise, 0.082° on roll)."""
    sc = scenario_from_dict({"duration": 8.0})
    art = artifacts[name.split("/")[1]] if "/" in name else None

    def rms(cfg):
        r = run(cfg, sc, Pipeline(cfg, name, art, reference=reference_of(sc)), 8.0)
        e = np.degrees(r.attitude - r.reference)[r.t > 2.0]
        return np.sqrt(np.mean(e ** 2, axis=0)), metrics(r)["control_moment_rms"]

    (on, moment_on), (off, moment_off) = rms(CFG), rms(with_values(CFG, {"controller.dither": False}))
    assert on.max() < 0.09, on
    assert off.max() > 0.12 and off.max() > 1.5 * on.max(), off  # the limit cycle the dither removes
    # what it costs: the servos carry the 25 Hz square wave (12.5-14.3 mN·m RMS; the hunt's 1-5.3)
    assert moment_off < 6.0 < moment_on < 16.0, (moment_off, moment_on)


@pytest.mark.parametrize("sway", [{}, {"sway_pitch_hz": 1.2, "sway_roll_hz": 0.8}], ids=["ramp", "sway"])
def test_a_plan_solved_ahead_and_corrected_equals_the_plan_solved_on_time(artifacts, sway):
    """mpc.solve_ahead: the QP of an outer tick is solved after the previous write from x̂(k+1|k); the
    tick's feedback phase moves it by the sensitivity times the innovation. Checked against a fresh
    solve from the same state at every outer tick of a closed-loop run (no constraint active here),
    with the base predicted as a ramp and with a modelled sway on two axes."""
    sc = load_scenario(SCENARIO_DIR / "compare.toml")
    cfg = config_from_dict({"mpc": {"solve_ahead": True}, "estimator": sway})
    p = Pipeline(cfg, "mpc/hinf", artifacts["hinf"], reference=reference_of(sc))
    ahead, feedback, worst = p.after_send, p._feedback, []
    saved = {}

    def after_send():
        saved["xi"] = p._xi_outer.copy()
        ahead()

    def check(x, sway):
        feedback(x, sway)
        corrected = (p._u0.copy(), p.mpc.theta_plan[:, :2].copy(), p._d_plan.copy(), p._xi_outer.copy())
        p._xi_outer[:] = saved["xi"]
        p.mpc.solver.update_settings(eps_abs=1e-7, eps_rel=1e-7, max_iter=4000)
        p._outer(x, sway, p.reference(p.t)[0])  # what the tick would have solved itself
        worst.append(max(np.abs(corrected[0] - p._u0).max(), np.abs(corrected[1] - p.mpc.theta_plan[:, :2]).max()))
        assert np.allclose(corrected[2], p._d_plan) and np.allclose(corrected[3], p._xi_outer)
        p._u0[:], p.mpc.theta_plan[:, :2], p._d_plan[:], p._xi_outer[:] = corrected

    p.after_send, p._feedback = after_send, check
    run(cfg, sc, p, 3.0)
    assert len(worst) >= 140 and p.mpc.stats.solves >= 2 * len(worst)
    assert max(worst) < 1e-3 and np.median(worst) < 1e-5, (max(worst), np.median(worst))


@pytest.fixture(scope="module")
def compare_runs(artifacts):
    sc = load_scenario(SCENARIO_DIR / "compare.toml")
    out = {}
    for name in CONFIGURATIONS:
        art = artifacts[name.split("/")[1]] if "/" in name else None
        r = run(CFG, sc, Pipeline(CFG, name, art, reference=reference_of(sc)), 10.0)
        out[name] = (r, metrics(r))
    return out


@pytest.mark.parametrize("name", CONFIGURATIONS)
def test_every_configuration_closes_the_loop_within_limits(compare_runs, name):
    r, m = compare_runs[name]
    assert pulses_in_limits(r, CFG)
    assert m["tracking_rms"] < 3.0 and m["tracking_max"] < 10.0  # the compare scenario: 10° and 15° moves
    assert r.stats["estimator"].rejected == 0 and r.stats["fresh"] > 0.9 * r.stats["ticks"]


def test_tuned_double_loops_track_better_than_the_tuned_pid_at_a_calm_command(compare_runs):
    """Both tuned for stability over the uncertainty set (`gspd tune`, `gspd tune --pid`; the pure H∞
    design with its own effort weight and gain), every double loop tracks under 0.95× the PID on the
    nominal compare scenario (0.88–0.92× on this seed against the PID tuned to convergence; 0.74–0.79×
    against its earlier gains; the H∞ rows were 1.16× at the mixed design's weights), at a command
    rate under 2× the PID's (1.2–1.3×; before the tuning it was 4–10×)."""
    pid = compare_runs["pid"][1]
    for name in ("mpc/hinf", "idmpc/hinf", "mpc/mixed", "idmpc/mixed"):
        m = compare_runs[name][1]
        assert m["tracking_rms"] < 0.95 * pid["tracking_rms"], (name, m["tracking_rms"], pid["tracking_rms"])
        assert m["effort_rate_rms"] < 2.0 * pid["effort_rate_rms"], name


def test_the_pure_hinf_design_has_its_own_effort_weight_and_gain():
    """design.hinf_w_effort enters the H∞ design's plant and design.hinf_inner_gain scales its K; the
    mixed design keeps design.w_effort and design.inner_gain."""
    from gspd.config import design_key
    from gspd.model import inner_plant

    hinf = config_from_dict({"design": {"kind": "hinf", "hinf_w_effort": 0.3, "w_effort": 0.9}})
    mixed = with_values(hinf, {"design.kind": "mixed"})
    u_row = lambda cfg: float(np.asarray(inner_plant(cfg, ("pitch",)).P.D)[1, -1])  # noqa: E731  z∞'s effort row
    assert u_row(hinf) == pytest.approx(0.3) and u_row(mixed) == pytest.approx(0.9)
    assert design_key(hinf, "inner_gain") == "design.hinf_inner_gain" and design_key(mixed, "inner_gain") == "design.inner_gain"


def test_corrupt_frames_are_counted_and_never_reach_the_servos(artifacts):
    sc = scenario_from_dict({"base": {"sinusoid": [{"axis": "roll", "amplitude_deg": 3.0, "frequency_hz": 1.0}]},
                             "faults": [{"at": 1.0, "duration": 1.0, "device": "ahrs", "kind": "bitflip", "probability": 0.02}]})
    p = Pipeline(CFG, "idmpc/mixed", artifacts["mixed"], reference=reference_of(sc))
    r = run(CFG, sc, p, 3.0)
    assert pulses_in_limits(r, CFG)
    assert r.stats["decoder"].checksum_errors > 0 and p.stats.stale > 0
    assert metrics(r, settle_s=2.2)["tracking_rms"] < 1.0


def test_the_mpc_peers_solve_the_runs_qps_to_the_same_first_moves(artifacts):
    """bench tick's peers (DAQP, CasADi/qpOASES) on QPs recorded from a closed-loop run: the same
    first moves as OSQP (to OSQP's eps 1e-3), none failed."""
    from gspd.bench import _peer_solves

    sc = load_scenario(SCENARIO_DIR / "compare.toml")
    p = Pipeline(CFG, "idmpc/mixed", artifacts["mixed"], reference=reference_of(sc))
    recorded, ahead = [], p.after_send

    def after_send():
        solves = p.mpc.stats.solves
        ahead()
        m = p.mpc
        if m.stats.solves > solves:
            recorded.append((m.P.data.copy(), m.qv.copy(), m.l.copy(), m.u.copy(), m.stats.solve_ns_last, m.u_plan[:, 0].copy()))

    p.after_send = after_send
    run(CFG, sc, p, 2.0)
    peers = _peer_solves(p, recorded[10:])
    assert set(peers) == {"daqp", "casadi/qpOASES"}
    for name, r in peers.items():
        assert r["available"] and r["solves"] >= 80 and r["failed"] == 0, (name, r)
        assert r["max_du"] < 2e-3, (name, r)  # OSQP stops at eps 1e-3; the active-set solvers are exact


def test_run_path_imports_neither_cvxpy_nor_matplotlib():
    code = ("import sys, gspd.control.pipeline, gspd.closedloop, gspd.design.artifact;"
            "bad = [m for m in ('cvxpy', 'matplotlib') if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_bench_compare_cli_writes_the_table(tmp_path):
    r = subprocess.run([sys.executable, "-m", "gspd", "bench", "compare", "--duration", "4", "--seeds", "2", "--json", str(tmp_path / "t.json"),
                        "--plot", str(tmp_path / "t.png"), "--workdir", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "t.json").read_text())
    names = [row["configuration"] for row in doc["rows"]]
    assert names == list(CONFIGURATIONS)
    for row in doc["rows"]:
        assert {"effort_rms", "tracking_rms", "tracking_max", "disturbance_rms", "improvement_pct"} <= set(row)
        lo, hi = row["tracking_rms_range"]
        assert row["seeds"] == 2 and lo <= row["tracking_rms"] <= hi
    assert next(r for r in doc["rows"] if r["configuration"] == "nlpid")["improvement_pct"] == 0.0
    assert (tmp_path / "t.png").stat().st_size > 10_000


@given(st.floats(-0.05, 0.05), st.sampled_from([1, -1]))
def test_limits_cut_is_the_slew_or_the_range_never_the_rounding(delta, direction):
    """What the anti-windup sees: a command inside one tick's slew and the travel is not cut (the 1 µs
    rounding moves it, and must not freeze an integral); one beyond is cut, with the sign of the
    angle it asked past, whichever way the servo is mounted."""
    raw = config_from_dict({})
    raw = config_from_dict({"servos": {a: {**raw["servos"][a], "direction": direction} for a in ("pitch", "yaw", "roll")}})
    lim = Limits(raw)
    out = [0, 0, 0]
    step_rad = lim.step[0] / abs(lim.scale[0])
    lim.apply([delta * step_rad * 10, 0.0, 0.0], out)  # from the centre: within ±0.5 step when |delta| ≤ 0.05
    assert lim.cut == [0, 0, 0]
    lim.last[:] = list(lim.center)
    lim.apply([3 * step_rad, -3 * step_rad, 0.0], out)
    assert lim.cut == [1, -1, 0]


def _platform_euler(servo, base_pitch: float) -> np.ndarray:
    """The plant's kinematics (sim.plant): platform YXZ Euler angles (pitch, yaw, roll) of gimbal
    joints `servo` (pitch, yaw, roll) on a base pitched by `base_pitch`."""
    rot = Rotation.from_euler(BASE_SEQ, [0.0, base_pitch, 0.0]) * Rotation.from_euler(GIMBAL_SEQ, [servo[1], servo[2], servo[0]])
    yaw, pitch, roll = rot.as_euler(BASE_SEQ)
    return np.array([pitch, yaw, roll])


@given(st.floats(-1.2, 1.2), st.floats(-0.15, 0.15), st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3))
def test_decoupler_is_the_gimbal_jacobian_and_its_inverse(pitch, base_pitch, u):
    """Servo angles J⁻¹·u move the platform's Euler angles by u, to first order, on a base pitched by
    β (the plant's own kinematics, differentiated numerically), and the inverse map gives u back."""
    d = Decoupler(True)
    servo, back = [0.0] * 3, [0.0] * 3
    d.to_servo(u, pitch, servo, base_pitch)
    d.to_platform(servo, pitch, back, base_pitch)
    assert np.allclose(back, u, atol=1e-9)
    h, s0 = 1e-6, np.array([pitch, 0.0, 0.0])
    moved = (_platform_euler(s0 + h * np.array(servo), base_pitch) - _platform_euler(s0 - h * np.array(servo), base_pitch)) / (2 * h)
    assert np.allclose(moved, u, atol=1e-5)
    d.to_servo(u, pitch, servo)  # level base: gspd.model.coupling's Jacobian
    assert np.allclose(coupling(pitch) @ np.array(servo), u, atol=1e-6)
    off = Decoupler(False)
    off.to_servo(u, pitch, servo)
    assert servo == list(u)


@given(st.lists(st.floats(-1.3, 1.3), min_size=3, max_size=3), st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3))
def test_euler_rates_invert_the_gyros_body_rates(angles, euler_rates):
    """The gyro measures body rates; the controllers need Euler-angle rates: rates_from_gyro inverts
    the plant's own map (sim.plant.euler_body_rates) wherever |pitch| ≤ 80°. Level, they agree."""
    pitch, yaw, roll = angles
    body = euler_body_rates(BASE_SEQ, (yaw, pitch, roll), (euler_rates[1], euler_rates[0], euler_rates[2]))
    out = [0.0] * 3
    rates_from_gyro(angles, body, out)
    assert np.allclose(out, euler_rates, rtol=1e-9, atol=1e-9)
    rates_from_gyro([0.0, yaw, 0.0], euler_rates, out)
    assert np.allclose(out, euler_rates)


# ------------------------------------------------------------------------------------ a known sway


def test_disturbance_rows_predict_the_resonator_exactly():
    """The MPC's prediction of [d, ḋ, h, ḣ]: a ramp for d, the resonator's own motion for h (its
    matrix exponential), and with no sway h's columns are the ramp's on zero states."""
    from scipy.linalg import expm

    from gspd.control.mpc import disturbance_rows

    t = np.linspace(0.0, 0.5, 26)
    P, Q = disturbance_rows(t, 1.2)
    w = 2 * math.pi * 1.2
    s = np.array([0.03, -0.1, 0.05, 0.2])
    for k, tk in enumerate(t):
        h = expm(np.array([[0.0, 1.0], [-w * w, 0.0]]) * tk) @ s[2:]
        assert P[k] @ s == pytest.approx(s[0] + s[1] * tk + h[0], abs=1e-12)
        assert Q[k] @ s == pytest.approx(s[1] + h[1], abs=1e-12)
    P0, Q0 = disturbance_rows(t, 0.0)
    assert np.allclose(P0[:, 2:], P0[:, :2]) and np.allclose(Q0[:, 2:], Q0[:, :2])


def test_the_estimator_locks_onto_a_known_sway_and_predicts_it():
    """The servo held still, the base swaying at 0.8 Hz: with the sway modelled the estimator's sway
    states carry it, and the MPC's prediction of the base over its horizon is far closer than the
    ramp's."""
    from gspd.control.mpc import disturbance_rows

    dt, f, amp = 0.005, 0.8, math.radians(5.0)
    lead = 0.3  # s ahead, inside the MPC's 0.5 s horizon
    errs = {}
    for hz in (0.0, f):
        est = Estimator(config_from_dict({"estimator": {"sway_roll_hz": hz}}))
        P, _ = disturbance_rows(np.array([lead]), hz)
        miss = []
        for k in range(12000):  # 60 s: the default sway_noise follows the sway's phase and amplitude in tens of seconds
            t = k * dt
            d = amp * math.sin(2 * math.pi * f * t)
            x = est.step([0.0, 0.0, d], [0.0, 0.0, amp * 2 * math.pi * f * math.cos(2 * math.pi * f * t)], np.zeros(3), True)
            h = est.sway[2]
            s = np.array([x[10] - h[0], x[11] - h[1], h[0], h[1]])
            if t >= 45.0:
                miss.append(P[0] @ s - amp * math.sin(2 * math.pi * f * (t + lead - est.N * dt)))
        errs[hz] = float(np.sqrt(np.mean(np.square(miss))))
        if hz:
            assert np.abs(est.sway[:2]).max() == 0.0  # no sway modelled on pitch and yaw
    assert errs[f] < 0.1 * errs[0.0], errs


def line_amplitude(t: np.ndarray, x: np.ndarray, hz: float) -> float:
    """The amplitude of `x`'s component at `hz` (its Fourier coefficient over the whole record)."""
    return float(2 * np.abs(np.mean(x * np.exp(-2j * math.pi * hz * t))))


def test_a_known_sway_is_rejected_in_closed_loop(artifacts):
    """The compare scenario's base sways at 1.2 Hz on pitch and 0.8 Hz on roll. On the lockstep rig,
    its plant off the config (servos 7.2 Hz, ζ 0.65), the double loop with those frequencies in
    `estimator.sway_*_hz` leaves far less of them in the error, and tracks better as a whole."""
    sc = load_scenario(SCENARIO_DIR / "compare.toml")
    cfg = config_from_dict({"estimator": {"sway_pitch_hz": 1.2, "sway_roll_hz": 0.8}})
    out = {}
    for name, c in (("ramp", CFG), ("sway", cfg)):
        r = run(c, sc, Pipeline(c, "idmpc/mixed", artifacts["mixed"], reference=reference_of(sc)), 20.0)
        keep = r.t >= 5.0
        err, t = np.degrees(r.attitude - r.reference)[keep], r.t[keep]
        out[name] = (line_amplitude(t, err[:, 0], 1.2), line_amplitude(t, err[:, 2], 0.8), float(np.sqrt(np.mean(err ** 2))))
    (p0, r0, rms0), (p1, r1, rms1) = out["ramp"], out["sway"]
    assert p1 < 0.6 * p0 and r1 < 0.55 * r0, out  # 0.55× and 0.45× (1.11° → 0.61°, 0.55° → 0.25°)
    assert rms1 < 0.85 * rms0, out  # 0.80× (0.699° → 0.558°)


def test_the_estimator_starts_the_base_at_rest_rate_and_the_delay_line_at_the_sample():
    """Started from a sample, the base's rate state ḋ is zero (the slow drift the model tracks, not
    the sway's instantaneous rate), while the delay line holds the sample as measured."""
    est = Estimator(CFG)
    angles, rates, servo = [0.05, -0.2, 0.1], [0.4, -0.3, 0.2], [0.01, 0.0, -0.02]
    est.reset(angles, rates, servo)
    assert np.allclose(est.x[0::4], servo) and np.allclose(est.x[2::4], np.subtract(angles, servo))
    assert np.all(est.x[1::4] == 0.0) and np.all(est.x[3::4] == 0.0)
    for i, f in enumerate(est.filters):
        xi = est.xi[est._starts[i]:est._starts[i + 1]]
        n = f.L.shape[0]
        assert np.allclose(xi[n::2], angles[i]) and np.allclose(xi[n + 1::2], rates[i])


def window_rms(r, axis: int, start: float, stop: float) -> float:
    keep = (r.t >= start) & (r.t < stop)
    return float(np.sqrt(np.mean(np.degrees(r.attitude - r.reference)[keep, axis] ** 2)))


def test_a_double_loop_started_on_a_swaying_base_tracks_from_its_first_second(artifacts):
    """The base already swaying when the loop starts (4° at 1.2 Hz on pitch, 20 °/s at the start):
    the error from 1 s to 3 s is the error after (started from the gyro's rate, the estimate carried
    the sway's rate as a ramp: 1.23× for 2 s), and a base turning steadily at the start (7.5 °/s of
    yaw) is learnt within 2.5 s, where the PID goes on lagging it."""
    sway = scenario_from_dict({"duration": 10.0, "base": {"sinusoid": [{"axis": "pitch", "amplitude_deg": 4.0, "frequency_hz": 1.2}]}})
    r = run(CFG, sway, Pipeline(CFG, "idmpc/mixed", artifacts["mixed"], reference=reference_of(sway)), 10.0)
    early, late = window_rms(r, 0, 1.0, 3.0), window_rms(r, 0, 3.0, 10.0)
    assert early <= 1.06 * late, (early, late)
    turn = scenario_from_dict({"duration": 4.0, "base": {"sinusoid": [{"axis": "yaw", "amplitude_deg": 60.0, "frequency_hz": 0.02}]}})
    lag = {name: window_rms(run(CFG, turn, Pipeline(CFG, name, artifacts["mixed"] if "/" in name else None,
                                                    reference=reference_of(turn)), 4.0), 1, 2.5, 4.0)
           for name in ("idmpc/mixed", "pid")}
    assert lag["idmpc/mixed"] < 0.5 * lag["pid"] and lag["idmpc/mixed"] < 0.15, lag


@pytest.mark.parametrize("compass", [True, False])
def test_a_heading_the_servos_magnet_pulls_is_a_pointing_error_and_ahrs_compass_false_takes_it_out(compass):
    """A magnet fixed to the base (the yaw servo's motor, 10° of heading error at 90° of servo) pulls
    the heading a compass-aided filter reports as the yaw servo turns. The vehicle turns 40°, the
    yaw lock turns the servo back: with the compass the loop holds the heading it reads, and the
    camera ends off by the e that solves e = 10°·sin(40° − e) (the servo turned back 40° − e): 5.6°;
    without it the heading is the gyro's, off by its bias's drift alone (11 °/h, 3σ under 0.1° in 12 s)."""
    sc = scenario_from_dict({"duration": 12.0, "ahrs": {"magnetic_yaw_error_deg": 10.0},
                             "base": {"step": [{"axis": "yaw", "at": 2.0, "amplitude_deg": 40.0, "rise_s": 2.0}]}})
    cfg = with_values(CFG, {"ahrs.compass": compass})
    r = run(cfg, sc, Pipeline(cfg, "pid", None, reference=reference_of(sc)), 12.0)
    end = r.t > 8.0
    true_yaw = np.degrees(r.attitude[end, 1] - r.reference[end, 1])
    read_yaw = np.degrees(r.measured[end, 1] - r.reference[end, 1])
    assert abs(float(np.mean(read_yaw))) < 0.3  # the loop holds what it reads, either way
    if compass:
        e = 0.0
        for _ in range(50):
            e = 10.0 * math.sin(math.radians(40.0 - e))
        assert abs(float(np.mean(true_yaw)) - e) < 0.3 and e > 5.0, (np.mean(true_yaw), e)
    else:
        assert abs(float(np.mean(true_yaw))) < 0.3, np.mean(true_yaw)
