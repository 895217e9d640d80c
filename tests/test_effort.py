"""The servos' control moment and power (gspd.effort): its physics, and what a lockstep run reports."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from gspd import effort
from gspd.closedloop import metrics, reference_of, run
from gspd.config import config_from_dict, load_config, with_values
from gspd.control.pipeline import Pipeline
from sim.scenario import scenario_from_dict

LOAD = load_config()["load"]
J = np.array([LOAD[a]["inertia_kgm2"] for a in effort.AXES])
B = np.array([LOAD[a]["viscous_Nms"] for a in effort.AXES])
C = np.array([LOAD[a]["coulomb_Nm"] for a in effort.AXES])
T = np.arange(400) * 0.005

rates = st.floats(-5.0, 5.0, allow_nan=False)


@given(st.tuples(rates, rates, rates))
def test_a_platform_still_in_space_costs_only_friction(w):
    """However fast the joints turn to cancel the base, a platform that does not move in space needs
    only the gear friction."""
    joint = np.tile(w, (len(T), 1))
    tau = effort.moments(T, np.zeros((len(T), 3)), joint, LOAD)
    assert np.allclose(tau, B * joint + C * np.tanh(joint / 1e-2))
    assert np.all(np.abs(tau) <= B * 5 + C + 1e-12)


@given(st.floats(0.1, 20.0), st.floats(0.01, 2.0))
def test_a_rigid_joint_on_a_shaking_base_carries_the_load_inertia(f, amp):
    """A joint held still while the platform is shaken: τ = J·α, the moment the base's vibration costs."""
    w = 2 * math.pi * f
    t = np.linspace(0, 2, 4001)
    rate = amp * np.sin(w * t)[:, None] * np.ones(3)
    tau = effort.moments(t, rate, np.zeros_like(rate), LOAD)
    inner = slice(10, -10)
    assert np.allclose(tau[inner], J * amp * w * np.cos(w * t)[inner, None], rtol=1e-3, atol=1e-4 * amp * w * J.max())


@settings(max_examples=50)
@given(st.floats(-1.0, 1.0), st.floats(-5.0, 5.0))
def test_power_is_never_negative_and_copper_loss_is_quadratic(tau1, w):
    tau = np.array([[tau1, 0.0, 0.0]])
    joint = np.array([[w, 0.0, 0.0]])
    p = effort.power(tau, joint, LOAD)[0]
    copper = LOAD["supply_V"] * LOAD["pitch"]["stall_current_A"] * (tau1 / LOAD["pitch"]["stall_torque_Nm"]) ** 2
    assert p >= 0 and p == pytest.approx(copper + max(tau1 * w, 0.0), rel=1e-12, abs=1e-15)


def _scenario(base_noise: bool) -> dict:
    noise = [{"axis": "pitch", "std_deg": 0.4, "cutoff_hz": 8.0}] if base_noise else []
    return scenario_from_dict({"seed": 2, "base": {"sinusoid": [{"axis": "pitch", "amplitude_deg": 4.0, "frequency_hz": 1.2}],
                                                   "noise": noise}})


@pytest.mark.parametrize("name", ["pid"])
def test_lockstep_moment_is_set_by_the_base_vibration_the_servos_carry(name):
    """On the rig the moment is physics before it is control: the same loop on a base that also
    vibrates at 8 Hz (above what a 9 Hz servo can cancel) needs several times the moment. Without
    the dead-band dither, whose own 25 Hz moment (≈ 12.5 mN·m RMS) would stand over both."""
    cfg = with_values(load_config(), {"controller.dither": False})
    out = {}
    for noisy in (False, True):
        sc = _scenario(noisy)
        r = run(cfg, sc, Pipeline(cfg, name, None, reference=reference_of(sc)), 4.0)
        assert r.load == sc["load"] and r.platform_rate.shape == r.joint_rate.shape == (len(r.t), 3)
        out[noisy] = metrics(r)
    assert out[True]["control_moment_rms"] > 2 * out[False]["control_moment_rms"]
    assert out[False]["control_moment_rms"] > 0 and out[True]["power_mean"] > out[False]["power_mean"]
    # the position effort moves far less: the servo angle still cancels about the same base motion
    assert out[True]["effort_rms"] < 1.3 * out[False]["effort_rms"]


def test_rolloff_above_the_pole_region_is_a_config_error():
    from gspd.tomlschema import ConfigError

    with pytest.raises(ConfigError) as err:
        config_from_dict({"design": {"rolloff_hz": 5.0, "rolloff_gain": 10.0}})
    assert err.value.key == "design.rolloff_gain"
