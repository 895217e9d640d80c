"""Seed 003's simulation section on its own gyro-platform model (gspd.paper): the model, the
designs, the MPC's prediction, the Table 1 / Fig. 9 comparison and its bad input."""

import json
import math
import subprocess
import sys

import control
import numpy as np
import pytest

from gspd.paper import bench, controllers as pc, model as pm, sim
from gspd.paper.params import case_from_dict, load_case
from gspd.tomlschema import ConfigError

pytestmark = pytest.mark.design


@pytest.fixture(scope="module")
def case():
    return load_case()


@pytest.fixture(scope="module")
def result(case):
    res, runs = bench.paper(case, sensitivity=False)
    return res


@pytest.mark.parametrize("key, value", [
    ("gyro.platform_inertia_kgm2", -1e-3),
    ("gyro.rotor_momentum_Nms", 0.0),
    ("gyro.gimbal_inertia_kgm2", 0.0),
    ("gyro.precession_damping_Nms", -0.1),
    ("run.rate_hz", 0.0),
    ("design.rolloff_gain", 100.0),
])
def test_non_physical_parameters_are_config_errors_naming_the_key(key, value):
    sec, name = key.split(".")
    with pytest.raises(ConfigError) as err:
        case_from_dict({sec: {name: value}})
    assert err.value.key == key


def test_design_coordinates_are_the_same_platform(case):
    """design_gyro is gyro_gsp in momentum coordinates: the same transfer at every frequency but the
    slowest, where the leak acts."""
    p = pm.params(case)
    G, Gd = control.ss(pm.gyro_gsp(p)), pm.design_gyro(p, 1e-6)
    for f in (0.5, 2.0, 10.0, 40.0):
        s = 2j * math.pi * f
        assert np.allclose(control.evalfr(Gd, s), control.evalfr(G, s), rtol=1e-4, atol=1e-9)


def test_no_precession_torque_changes_the_platform_momentum(case):
    """The uncontrollable mode the LMIs refuse (hence the design's leak): J f' + H q is moved by T_d only."""
    p = pm.params(case)
    d = sim.discrete_plant(p, 0.005)
    h = np.zeros(12)
    for c in range(3):
        h[4 * c + 1], h[4 * c + 2] = p.J, p.H
    assert np.allclose(h @ d.Bu, 0, atol=1e-12)
    assert np.allclose(h @ d.A, h, atol=1e-12)
    assert np.any(np.abs(h @ d.Bd) > 1e-4)


@pytest.fixture(scope="module")
def designs(case):
    return bench.design_all(case)


def test_designs_are_stable_on_the_coupled_platform_nominal_and_uncertain(case, designs):
    for uncertain in (False, True):
        p = pm.params(case, uncertain)
        plant = sim.discrete_plant(p, 1 / case["run"]["rate_hz"])
        for d in (designs.hinf, designs.mixed):
            A, _, _ = pc.closed_loop(plant, pc.assemble(d), case["design"]["torque_scale_mNm"] * pm.MNM)
            ev = np.abs(np.linalg.eigvals(A))
            assert np.sum(np.abs(ev - 1) < 1e-9) == 3  # the three momentum modes, whatever K does
            assert pc.spectral_radius(A, p) < 1.0


def test_a_decentralized_pure_hinf_loop_that_the_coupling_destabilizes_is_refused(case):
    with pytest.raises(bench.SynthesisError, match="unstable on the coupled platform.*w_effort"):
        bench.design_all(case_from_dict({"design": {"w_effort": 0.05}}))


def test_mpc_prediction_is_the_simulated_inner_loop(case, designs):
    """The outer loop's model of the inner loop closed around the platform reproduces the simulation
    step for step (no noise, no disturbance, U0 = 0)."""
    dt = 1 / case["run"]["rate_hz"]
    plant = sim.discrete_plant(pm.params(case), dt)
    sig = sim.signals(case, disturbance=False)
    sig = sim.Signals(sig.t[:300], sig.r[:300], sig.rdot[:300], sig.Td[:300], 0 * sig.noise[:300])
    loop = pc.DoubleLoop(case, plant, designs.mixed, sig.r, sig.rdot, id_terms=False)

    class InnerOnly:
        def reset(self):
            loop.inner.reset()

        def step(self, k, y, r, rdot, sat):
            return loop.us * loop.inner.step(y[:3] - r, y[3:] - rdot, sat)

    run = sim.simulate("inner", plant, sig, InnerOnly(), limit=1e9, settle_s=0)
    A, B, Br = pc.closed_loop(plant, loop.art, loop.us)
    z = np.zeros(A.shape[0])
    S = []
    for k in range(300):
        S.append(plant.C[:3] @ z[:12])
        z = A @ z + Br @ np.concatenate([sig.r[k], sig.rdot[k]])
    assert np.allclose(np.array(S), run.s, atol=1e-9)


def test_table1_orderings_on_the_paper_model(result):
    t = result["table1"]
    e = {k: v["effort_rms_mNm"] for k, v in t.items()}
    for k in bench.CONFIGURATIONS[1:]:
        assert e[k] < 0.5 * e["nlpid"]  # the NLPID without stabilization swings against the disturbance
        assert t[k]["tracking_rms_deg"] < 0.3 * t["nlpid"]["tracking_rms_deg"]
    assert tuple(sorted(e, key=e.get)) == bench.PAPER_ORDER
    # the H2 part's saving is in the noise-driven moment and the command rate
    for outer in ("mpc", "idmpc"):
        mixed, hinf = t[f"{outer}/mixed"], t[f"{outer}/hinf"]
        assert mixed["noise_effort_rms_mNm"] < 0.8 * hinf["noise_effort_rms_mNm"]
        assert mixed["effort_rate_rms_mNm_s"] < 0.8 * hinf["effort_rate_rms_mNm_s"]
        assert abs(mixed["tracking_rms_deg"] / hinf["tracking_rms_deg"] - 1) < 0.05
    assert t["mpc/mixed"]["improvement_pct"] == pytest.approx(100 * (1 - e["mpc/mixed"] / e["nlpid"]))


def test_fig9_every_double_loop_holds_the_uncertain_platform(result):
    f = result["fig9"]
    for k in bench.CONFIGURATIONS[1:]:
        assert f[k]["finite"] and f[k]["tracking_max_deg"] < 6.0
    assert f["nlpid"]["tracking_rms_deg"] > 5 * f["mpc/mixed"]["tracking_rms_deg"]


def test_claims_are_the_numbers(result):
    """Each claim's verdict is recomputed from the tables (the ID claim fails on this model: the
    inner loop already integrates, and the ID terms' gain is on the trajectory alone)."""
    def c(start):
        return next(x["holds"] for x in result["claims"] if x["claim"].startswith(start))

    f, tr = result["fig9"], result["trajectory"]
    assert c("the ID terms buy tracking under") == (f["idmpc/mixed"]["tracking_rms_deg"] < f["mpc/mixed"]["tracking_rms_deg"]
                                                  and f["idmpc/hinf"]["tracking_rms_deg"] < f["mpc/hinf"]["tracking_rms_deg"])
    assert tr["idmpc/mixed"]["tracking_rms_deg"] < 0.5 * tr["mpc/mixed"]["tracking_rms_deg"]
    assert c("(not the paper's) the ID terms") is True


def test_sensitivity_scales_one_parameter():
    c = load_case()
    s = bench.scaled(c, {"gyro": {"rotor_momentum_Nms": 2.0}})
    assert s["gyro"]["rotor_momentum_Nms"] == 2 * c["gyro"]["rotor_momentum_Nms"]
    assert s["gyro"]["platform_inertia_kgm2"] == c["gyro"]["platform_inertia_kgm2"]


@pytest.mark.cli
def test_bench_paper_cli(tmp_path):
    out, png = tmp_path / "paper.json", tmp_path / "paper.png"
    r = subprocess.run([sys.executable, "-m", "gspd", "bench", "paper", "--no-sensitivity", "--json", str(out),
                        "--plot", str(png)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "[holds] the five rows in Table 1's order" in r.stdout
    doc = json.loads(out.read_text())
    assert set(doc["table1"]) == set(bench.CONFIGURATIONS) and png.stat().st_size > 10_000


@pytest.mark.cli
def test_bench_paper_bad_model_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[gyro]\nrotor_momentum_Nms = 0.0\n")
    r = subprocess.run([sys.executable, "-m", "gspd", "bench", "paper", "--model", str(bad)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 78
    assert "gyro.rotor_momentum_Nms" in r.stderr and "Traceback" not in r.stderr
