"""The run-time loop guard in closed loop on the lockstep rig (simulated time): quiet on the nominal
rig, and on rigs that swing it trips before the error reaches guard.max_error_deg."""

import math

import numpy as np
import pytest

from gspd.closedloop import reference_of, run
from gspd.config import AXES, config_from_dict, load_config
from gspd.control.pipeline import Pipeline
from gspd.daemon.loopguard import LoopGuard
from gspd.robust import rig_scenario
from sim.scenario import SCENARIO_DIR, load_scenario

pytestmark = pytest.mark.design
CFG = load_config()
BASE = load_scenario(SCENARIO_DIR / "compare.toml")
DETUNED = config_from_dict({"estimator": {"disturbance_accel": 0.1}})  # not in the design fingerprint: same artifacts


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    from gspd.bench import design_artifacts

    return design_artifacts(CFG, tmp_path_factory.mktemp("guard"))


def rig(latency_s=0.004, freq_scale=1.0, pitch_deg=0.0):
    return {"servo_freq_scale": dict.fromkeys(AXES, freq_scale), "servo_damping": dict.fromkeys(AXES, 0.8),
            "slew_scale": dict.fromkeys(AXES, 1.0), "ahrs_latency_s": latency_s, "extra_delay_s": 0.0, "noise_scale": 1.0,
            "operating_pitch_deg": pitch_deg}


def guarded(artifacts, name, sample, duration=8.0, cfg=CFG):
    """The double loop with the daemon's guard and PID fallback on a sampled rig: when it tripped, and
    the true attitude error's peak over the whole run (hand-over included)."""
    sc = rig_scenario(cfg, BASE, sample)
    ref = reference_of(sc)
    g = (LoopGuard(cfg["guard"], 1.0 / cfg["loop"]["rate_hz"]), Pipeline(cfg, cfg["guard"]["fallback"], reference=ref))
    r = run(cfg, sc, Pipeline(cfg, name, artifacts[name.split("/")[1]], reference=ref), duration, guard=g)
    trip = r.stats["guard_trip"]
    return (None if trip is None else trip[0]), float(np.degrees(np.abs(r.attitude - r.reference)[r.t >= 0.05].max()))


@pytest.mark.parametrize("name", ["mpc/hinf", "idmpc/mixed"])
def test_quiet_on_the_nominal_rig_at_8_ms_and_pitched_45_deg(artifacts, name):
    """Pitched 45°, roll's gain would be 1.41 without the decoupler (gspd.control.decoupler): it swung."""
    for sample in (rig(), rig(latency_s=0.008), rig(pitch_deg=45.0)):
        t, peak = guarded(artifacts, name, sample)
        assert t is None, (sample["ahrs_latency_s"], t)


@pytest.mark.parametrize("sample", [rig(latency_s=0.020), rig(latency_s=0.025), rig(freq_scale=0.55)],
                         ids=["20 ms latency", "25 ms latency", "servos at 0.55x"])
def test_trips_before_the_swing_reaches_the_bound(artifacts, sample):
    """A loop that swings on these rigs: the estimator as fast as before `gspd tune` (the tuned loop
    holds on all three; the guard is for the loop nobody tuned for the rig it runs on)."""
    t, peak = guarded(artifacts, "idmpc/mixed", sample, cfg=DETUNED)
    assert t is not None and peak < CFG["guard"]["max_error_deg"], (t, peak)
    assert math.isfinite(peak)
