"""LMI synthesis against independent references (SLICOT through python-control), and the rig design."""

import json
import math
import subprocess
import sys
import warnings

import control
import numpy as np
import pytest

from gspd.config import config_from_dict, load_config
from gspd.design.artifact import ArtifactError, check_fingerprint, load_artifact, write_artifact
from gspd.design.lmi import Disk, HalfPlane, Sector, SynthesisError, h2_lmi, hinf_lmi, in_region, mixed_h2hinf
from gspd.design.pareto import knee_index
from gspd.design.verify import h2_norm, hinf_norm, sweep_peak, tustin_to_continuous
from gspd.model import coupling, delay, gyro_gsp, inner_plant, loop_delay, servo_axis

pytestmark = pytest.mark.design  # LMI syntheses or closed loops on designed controllers

warnings.filterwarnings("ignore", message="Solution may be inaccurate")

# Scherer, Gahinet & Chilali 1997, Example 7, as in python-control's examples.
A = np.array([[0, 10, 2], [-1, 1, 0], [0, 2, -5]], dtype=float)
B1 = np.array([[1], [0], [1]], dtype=float)
B2 = np.array([[0], [1], [0]], dtype=float)
C2 = np.array([[0, 1, 0]], dtype=float)
D21 = np.array([[2.0]])


def ex7_hinf():
    C1 = np.array([[1, 0, 0], [0, 0, 0]], dtype=float)
    D12 = np.array([[0], [1]], dtype=float)
    return control.ss(A, np.hstack([B1, B2]), np.vstack([C1, C2]), np.block([[np.zeros((2, 1)), D12], [D21, np.zeros((1, 1))]]))


def ex7_h2():
    C1 = np.array([[0, 1, 0], [0, 0, 1], [0, 0, 0]], dtype=float)
    D12 = np.array([[0], [0], [1]], dtype=float)
    return control.ss(A, np.hstack([B1, B2]), np.vstack([C1, C2]), np.block([[np.zeros((3, 1)), D12], [D21, np.zeros((1, 1))]]))


def ex7_mixed():
    Ph, P2 = ex7_hinf(), ex7_h2()
    C = np.vstack([np.asarray(Ph.C)[:2], np.asarray(P2.C)[:3], C2])
    D = np.vstack([np.asarray(Ph.D)[:2], np.asarray(P2.D)[:3], [[2.0, 0.0]]])
    return control.ss(A, np.hstack([B1, B2]), C, D)


def random_plant(seed: int) -> control.StateSpace:
    """A random 3-state plant satisfying hinfsyn's rank conditions (D12 full column, D21 full row rank)."""
    rng = np.random.default_rng(seed)
    n = 3
    Ar = rng.normal(size=(n, n))
    Ar -= (np.max(np.linalg.eigvals(Ar).real) - 0.5) * np.eye(n)  # one unstable mode
    B = np.hstack([rng.normal(size=(n, 1)), rng.normal(size=(n, 1))])
    C1 = np.vstack([rng.normal(size=(1, n)), np.zeros((1, n))])
    C = np.vstack([C1, rng.normal(size=(1, n))])
    D = np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    return control.ss(Ar, B, C, D)


def test_ex7_hinf_matches_hinfsyn_and_published():
    P = ex7_hinf()
    K, gamma = hinf_lmi(P, 1, 1)
    _, _, gam_ref, _ = control.hinfsyn(P, 1, 1)
    assert gam_ref == pytest.approx(9.508, abs=1e-3)  # SGC97 / anchors §3.3
    assert gamma == pytest.approx(gam_ref, rel=0.01) and gamma >= gam_ref * (1 - 1e-4)
    assert hinf_norm(P.lft(K, 1, 1)) == pytest.approx(gamma, rel=1e-6)


def test_ex7_h2_matches_h2syn_and_published():
    P = ex7_h2()
    _, h2 = h2_lmi(P, 1, 1)
    ref = h2_norm(P.lft(control.h2syn(P, 1, 1), 1, 1))
    assert ref == pytest.approx(7.748, abs=1e-3)
    assert h2 == pytest.approx(ref, rel=0.01)


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_random_plants_against_slicot(seed):
    P = random_plant(seed)
    _, _, gam_ref, _ = control.hinfsyn(P, 1, 1)
    _, gamma = hinf_lmi(P, 1, 1)
    assert gamma == pytest.approx(gam_ref, rel=0.01)
    _, h2 = h2_lmi(P, 1, 1)
    assert h2 == pytest.approx(h2_norm(P.lft(control.h2syn(P, 1, 1), 1, 1)), rel=0.01)


@pytest.mark.parametrize("gamma", [None, 100.0])
def test_mixed_actuals_within_bounds(gamma):
    d = mixed_h2hinf(ex7_mixed(), 1, 1, z_inf=[0, 1], w_inf=[0], z_2=[2, 3, 4], w_2=[0], gamma=gamma)
    s = d.summary()
    assert s["gamma_actual"] <= s["gamma_bound"] and s["h2_actual"] <= s["h2_bound"]
    assert s["gamma_actual"] >= 9.508 * (1 - 1e-3)  # never below the H∞ optimum
    if gamma is not None:
        assert s["gamma_bound"] == gamma


def test_discrete_designs_verified_in_discrete_time():
    dt = 0.01
    Pd = control.c2d(ex7_hinf(), dt)
    d = hinf_lmi(Pd, 1, 1, design=True)
    assert d.K.dt == dt and d.verification.stable and d.verification.abscissa < 1
    cl = Pd.lft(d.K, 1, 1)
    assert hinf_norm(cl) == pytest.approx(d.gamma, rel=1e-6) and d.gamma <= d.gamma_bound * (1 + 1e-4)
    assert d.gamma == pytest.approx(9.508, rel=0.01)  # fast sampling: close to the continuous optimum
    P2d = control.c2d(ex7_h2(), dt)
    d2 = h2_lmi(P2d, 1, 1, design=True)
    assert d2.h2 <= d2.h2_bound and d2.h2 == pytest.approx(7.748 * math.sqrt(dt), rel=0.02)
    m = mixed_h2hinf(control.c2d(ex7_mixed(), dt), 1, 1, z_inf=[0, 1], w_inf=[0], z_2=[2, 3, 4], w_2=[0], gamma=100.0)
    assert m.gamma <= 100.0 and m.h2 <= m.h2_bound and m.K.dt == dt


@pytest.mark.parametrize("region", [[Disk(15.0)], [HalfPlane(1.0)], [Sector(math.radians(50))], [Disk(20.0), HalfPlane(0.5)]])
def test_continuous_pole_regions_respected(region):
    d = hinf_lmi(ex7_hinf(), 1, 1, region=region, design=True)
    assert in_region(d.verification.poles, region) == []


def test_unconstrained_optimum_has_fast_poles_that_a_disk_removes():
    fast = hinf_lmi(ex7_hinf(), 1, 1, design=True).verification.poles
    tame = hinf_lmi(ex7_hinf(), 1, 1, region=[Disk(10.0)], design=True).verification.poles
    assert np.max(np.abs(tame)) < 10.0 < np.max(np.abs(fast))


def test_discrete_disk_region_respected():
    d = hinf_lmi(control.c2d(ex7_hinf(), 0.05), 1, 1, region=[Disk(0.9)], design=True)
    assert np.max(np.abs(d.verification.poles)) < 0.9


def test_bad_plants_are_named():
    P = ex7_hinf()
    # u cannot reach an unstable mode
    Abad = np.diag([1.0, -1.0, -2.0])
    Pu = control.ss(Abad, np.hstack([[[1], [1], [1]], [[0], [1], [1]]]), P.C, P.D)
    with pytest.raises(SynthesisError, match="not stabilizable"):
        hinf_lmi(Pu, 1, 1)
    Pd = control.ss(Abad, np.hstack([[[1], [1], [1]], [[1], [1], [1]]]), np.vstack([[[1, 1, 1], [0, 0, 0]], [[0, 1, 1]]]), P.D)
    with pytest.raises(SynthesisError, match="not detectable"):
        hinf_lmi(Pd, 1, 1)
    with pytest.raises(SynthesisError, match="infeasible"):
        mixed_h2hinf(ex7_mixed(), 1, 1, z_inf=[0, 1], w_inf=[0], z_2=[2, 3, 4], w_2=[0], gamma=5.0)  # below 9.508
    with pytest.raises(SynthesisError, match="D22"):
        hinf_lmi(control.ss(A, np.hstack([B1, B2]), np.vstack([[[1, 0, 0]], C2]), [[0, 1], [2, 1]]), 1, 1)


def test_norms_against_sweep_and_tustin():
    G = control.ss(control.tf([1, 0.5], [1, 0.2, 4]))
    assert hinf_norm(G) == pytest.approx(sweep_peak(G, 20000), rel=1e-4)
    Gd = control.c2d(G, 0.05)
    w = np.array([0.3, 2.0, 10.0])
    assert np.allclose(Gd.frequency_response(w).magnitude.ravel(),
                       tustin_to_continuous(Gd).frequency_response(2 / 0.05 * np.tan(w * 0.05 / 2)).magnitude.ravel())


# ------------------------------------------------------------------------------------ models


def test_coupling_is_identity_level_and_mixes_when_pitched():
    assert np.allclose(coupling(0.0), np.eye(3), atol=1e-8)
    J = coupling(math.radians(60))
    assert abs(J[1, 2]) > 0.3 or abs(J[2, 1]) > 0.3  # yaw and roll mix at large pitch


def test_servo_and_delay_models():
    s = servo_axis(9.0, 0.8)
    assert control.dcgain(s)[0] == pytest.approx(1.0)
    tau = 0.02
    dl = delay(tau, 3)
    w = 20.0
    phase = np.angle(dl.frequency_response([w]).complex.ravel()[0])
    assert phase == pytest.approx(-w * tau, abs=1e-3)
    d = loop_delay(load_config())
    assert d.frame_hold == 0.01 and d.total == pytest.approx(0.01 + 34 * 10 / 115200 + 0.004 + 0.0025)


def test_inner_plant_shapes():
    ip = inner_plant(load_config())
    assert (ip.P.ninputs, ip.P.noutputs, ip.nmeas, ip.ncon) == (12, 24, 9, 3)
    one = inner_plant(load_config(), ("yaw",))
    assert (one.P.nstates, one.P.ninputs, one.P.noutputs) == (6, 4, 8)


def test_gyro_gsp_model():
    G = gyro_gsp()
    assert (G.ninputs, G.noutputs, G.nstates) == (6, 6, 12)
    assert np.all(np.real(G.poles()) <= 1e-9)  # marginal: the platform angle integrates torque
    # eqs. (2)-(10): channel X holds f_x and q_z, and s_x = q_z + f_z, s_y = q_x + f_x, s_z = q_y + f_y.
    # A precession torque on channel X moves q_z (s_x) and, through -H q_z', f_x (s_y), never s_z.
    T = np.linspace(0, 0.2, 50)
    U = np.zeros((6, 50))
    U[0] = 1e-3
    step = control.forced_response(G, T=T, U=U)
    assert abs(step.outputs[0, -1]) > 1e-4 and abs(step.outputs[1, -1]) > 1e-4 and np.allclose(step.outputs[2], 0)
    # and the platform turns against the gyro's precession: f_x < 0 for a positive torque
    assert step.states[0, -1] < 0


def test_knee_of_a_synthetic_front():
    g = np.geomspace(1, 100, 21)
    h = 1 + 50 / (g - 0.5)  # an L-shaped front
    k = knee_index(g, h)
    assert 2 <= k <= 10


# ------------------------------------------------------------------------------------ the rig


@pytest.fixture(scope="module")
def rig_design():
    from gspd.design.rig import design_rig

    return design_rig(load_config())


def test_default_rig_design_is_robust(rig_design):
    assert rig_design.discrete.stable and rig_design.continuous.stable
    assert len(rig_design.robustness) == 9 and all(r["stable"] for r in rig_design.robustness)
    for a in rig_design.axes:
        s = a.design.summary()
        assert s["gamma_actual"] <= s["gamma_bound"] and s["h2_actual"] <= s["h2_bound"]
        assert s["max_pole_abs"] < 2 * math.pi * 25  # the pole region: realizable at 200 Hz


def test_artifact_round_trip_and_fingerprint(rig_design, tmp_path):
    cfg = load_config()
    path = tmp_path / "c.json"
    write_artifact(path, rig_design.K, fingerprint=cfg.design_fingerprint(), rig="kntu", kind="mixed", summary=rig_design.summary())
    art = load_artifact(path)
    assert np.allclose(art.A, rig_design.K.A) and art.dt == 0.005
    check_fingerprint(art, cfg)
    other = config_from_dict({"servos": {"pitch": {"natural_freq_hz": 12.0}}})
    with pytest.raises(ArtifactError, match="fingerprint"):
        check_fingerprint(art, other)
    # ports do not shape K: moving the device does not invalidate the design
    check_fingerprint(art, config_from_dict({"ahrs": {"port": "/dev/ttyACM3"}}))
    doc = json.loads(path.read_text())
    assert {"A", "B", "C", "D"} <= set(doc["K"]) and doc["software"]["clarabel"] and doc["created"]


def test_an_artifact_runs_only_with_the_loop_keys_its_whole_loop_check_verified(rig_design, tmp_path):
    """The estimator, MPC and uncertainty keys do not shape K, so they are not in the fingerprint,
    but the whole-loop check verified them: `gspd run` refuses a loop retuned after its design,
    naming what changed, and one no `gspd design` verified."""
    from gspd.design.artifact import artifact_for

    here = {"controller": {"artifact": str(tmp_path / "c.json")}}
    cfg = config_from_dict(here)
    summary = rig_design.summary()
    write_artifact(tmp_path / "c.json", rig_design.K, fingerprint=cfg.design_fingerprint(), rig="kntu", kind="mixed", summary=summary)
    with pytest.raises(ArtifactError, match="holds no whole-loop check"):
        artifact_for(cfg)
    summary["whole_loop"] = {"nominal_stable": True, "keys": cfg.loop_keys()}
    write_artifact(tmp_path / "c.json", rig_design.K, fingerprint=cfg.design_fingerprint(), rig="kntu", kind="mixed", summary=summary)
    assert artifact_for(cfg) is not None
    assert artifact_for(config_from_dict({**here, "ahrs": {"port": "/dev/ttyACM3"}, "guard": {"margin": 2.0}})) is not None
    # how the QP is solved is not what the check verified: an iteration bound needs no new design
    assert artifact_for(config_from_dict({**here, "mpc": {"max_iter": 200, "solve_ahead": False}})) is not None
    summary["whole_loop"]["keys"]["mpc"]["max_iter"] = 77  # as an older gspd recorded the run-only keys too
    write_artifact(tmp_path / "c.json", rig_design.K, fingerprint=cfg.design_fingerprint(), rig="kntu", kind="mixed", summary=summary)
    assert artifact_for(cfg) is not None
    for change, named in (({"estimator": {"sway_pitch_hz": 1.2}}, "estimator.sway_pitch_hz 0.0 → 1.2"),
                          ({"mpc": {"q_error": 5e4}}, "mpc.q_error"),
                          ({"uncertainty": {"ahrs_latency_s": [0.0, 0.02]}}, "uncertainty.ahrs_latency_s [0.0, 0.016] → [0.0, 0.02]")):
        with pytest.raises(ArtifactError, match="run `gspd design` again") as exc:
            artifact_for(config_from_dict({**here, **change}))
        assert named in str(exc.value), exc.value
    (tmp_path / "bad.json").write_text('{"format": "something"}')
    with pytest.raises(ArtifactError, match="not a gspd controller"):
        load_artifact(tmp_path / "bad.json")
    with pytest.raises(ArtifactError, match="no such"):
        load_artifact(tmp_path / "missing.json")


def _gspd(*args, cwd):
    return subprocess.run([sys.executable, "-m", "gspd", *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_cli_config_error_and_design_error_codes(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[design]\nkind = 'lqg'\n")
    r = _gspd("design", "--config", str(bad), "--out", str(tmp_path / "c.json"), cwd=tmp_path)
    assert r.returncode == 78 and "design.kind" in r.stderr and "'mixed'" in r.stderr
    tight = tmp_path / "tight.toml"
    tight.write_text("[design]\ngamma = 1e-6\n")
    r = _gspd("design", "--config", str(tight), "--out", str(tmp_path / "c.json"), cwd=tmp_path)
    assert r.returncode == 65 and "infeasible" in r.stderr
    assert not (tmp_path / "c.json").exists()


def test_cli_design_writes_a_matching_artifact(tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text("[rig]\nname = 'bench'\n[ahrs]\nport = '/tmp/x'\n")
    r = _gspd("design", "--config", str(cfg), "--out", str(tmp_path / "c.json"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "9/9 stable" in r.stdout
    art = load_artifact(tmp_path / "c.json")
    check_fingerprint(art, load_config(cfg))
    assert art.meta["rig"] == "bench" and art.meta["design"]["closed_loop_discrete"]["stable"] is True


def test_gspd_design_exports_its_public_functions_without_loading_the_solvers_for_the_run_path():
    import gspd.design as design
    from gspd.design import lmi, rig

    assert design.hinf_lmi is lmi.hinf_lmi and design.design_rig is rig.design_rig and "SynthesisError" in design.__all__
    code = "import sys, gspd.design, gspd.design.artifact; assert 'cvxpy' not in sys.modules, 'cvxpy loaded'"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def test_effort_rolloff_takes_high_frequencies_out_of_the_inner_command():
    """design.rolloff_*: the H2 part pays for the command above the corner, so the synthesized K passes
    less of the measured error's high-frequency content (AHRS noise, vibration) to the servo."""
    from gspd.design.rig import design_axis

    flat = design_axis(load_config(), "yaw").design.K
    cfg = config_from_dict({"design": {"rolloff_hz": 2.0, "rolloff_gain": 10.0}})
    ip = inner_plant(cfg, ("yaw",))
    assert ip.P.nstates == inner_plant(load_config(), ("yaw",)).P.nstates + 1
    rolled = design_axis(cfg, "yaw").design.K
    hf = lambda K: abs(control.evalfr(K[0, 0], 2j * math.pi * 40.0))  # noqa: E731  e → u at 40 Hz
    assert hf(rolled) < 0.7 * hf(flat)
