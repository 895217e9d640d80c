"""The run-time loop guard: its statistic (per tick and over a run, the same), its bounds from the
design, and in closed loop on the lockstep rig (simulated time) quiet inside the uncertainty set,
tripping before the error reaches guard.max_error_deg on rigs beyond it."""

import math

import numpy as np
import pytest

from gspd.closedloop import reference_of, run
from gspd.config import AXES, config_from_dict, load_config
from gspd.control.estimator import RESYNC_S
from gspd.control.pipeline import Pipeline, guard_fallback
from gspd.daemon.loopguard import LoopGuard
from gspd.design.guardbounds import guard_bounds
from gspd.robust import rig_scenario
from sim.scenario import SCENARIO_DIR, load_scenario

pytestmark = pytest.mark.design
CFG = load_config()
BASE = load_scenario(SCENARIO_DIR / "compare.toml")
DETUNED = config_from_dict({"estimator": {"disturbance_accel": 0.1, "gyro_noise": 5.2e-4}})  # not in the design fingerprint: same artifacts


@pytest.fixture(scope="module")
def artifacts(default_designs):
    return default_designs()  # CFG's: the defaults (tests/conftest.py)


def rig(latency_s=0.004, freq_scale=1.0, pitch_deg=0.0, damping=0.8):
    return {"servo_freq_scale": dict.fromkeys(AXES, freq_scale), "servo_damping": dict.fromkeys(AXES, damping),
            "slew_scale": dict.fromkeys(AXES, 1.0), "ahrs_latency_s": latency_s, "extra_delay_s": 0.0, "noise_scale": 1.0,
            "operating_pitch_deg": pitch_deg}


def guarded(artifacts, name, sample, duration=8.0, cfg=CFG):
    """The double loop with the daemon's guard and PID fallback on a sampled rig: when it tripped, and
    the true attitude error's peak over the whole run (hand-over included)."""
    sc = rig_scenario(cfg, BASE, sample)
    ref = reference_of(sc)
    art = artifacts[name.split("/")[1]]
    g = (LoopGuard(cfg["guard"], 1.0 / cfg["loop"]["rate_hz"], guard_bounds(cfg, art, name)),
         guard_fallback(cfg, ref))
    r = run(cfg, sc, Pipeline(cfg, name, art, reference=ref), duration, guard=g)
    trip = r.stats["guard_trip"]
    return (None if trip is None else trip[0]), float(np.degrees(np.abs(r.attitude - r.reference)[r.t >= 0.05].max()))


@pytest.mark.parametrize("name", ["mpc/hinf", "idmpc/mixed"])
def test_quiet_inside_the_set(artifacts, name):
    """The nominal rig, 8 ms of latency and pitched ±45° (a 45° move in 1 s at the start: the
    correction, not the command, is watched), past the 12 s bump. Not the set's slow, lightly damped,
    late corner: there the mixed loop's roll rings up to 9° after the 15° pan at 6 s (the axes'
    coupling, which the per-axis model leaves out) and the guard takes it at 8.5 s."""
    for sample in (rig(), rig(latency_s=0.008), rig(pitch_deg=45.0), rig(pitch_deg=-45.0)):
        t, peak = guarded(artifacts, name, sample, duration=13.0)
        assert t is None, (sample, t)


@pytest.mark.parametrize("sample", [rig(latency_s=0.060), rig(freq_scale=0.4, damping=0.4)], ids=["60 ms latency", "servos at 0.4x"])
def test_trips_the_tuned_loop_before_its_swing_reaches_the_bound(artifacts, sample):
    """Far outside the set the tuned loop swings (unguarded past 10° within 2.1 s at 60 ms, 5.6 s on
    servos at 0.4× and ζ 0.4): the guard hands over after the arming, and the PID holds."""
    t, peak = guarded(artifacts, "idmpc/mixed", sample, duration=7.0)
    assert t is not None and CFG["guard"]["arm_s"] < t, t
    assert peak < CFG["guard"]["max_error_deg"], (t, peak)


class Moves:
    """A pipeline Reference: the reference generator's time-optimal moves (commands.max_rate_dps and
    max_accel_dps2) to `goals` = [(t, axis, degrees)], as a client's pointing commands make them."""

    def __init__(self, cfg, goals):
        from gspd.control.reference import Profile

        c = cfg["commands"]
        v, a = math.radians(c["max_rate_dps"]), math.radians(c["max_accel_dps2"])
        self.plans, at = [[Profile()] for _ in AXES], [0.0] * 3
        for t, i, goal in goals:
            self.plans[i].append(Profile.plan(t, at[i], 0.0, math.radians(goal), v, a))
            at[i] = math.radians(goal)
        self._r, self._rd = np.zeros(3), np.zeros(3)

    def _at(self, i, t):
        return next(p for p in reversed(self.plans[i]) if p.t0 <= t or p is self.plans[i][0]).at(t)

    def __call__(self, t):
        for i in range(3):
            self._r[i], self._rd[i] = self._at(i, t)
        return self._r, self._rd

    def horizon(self, ts):
        out = np.array([[self._at(i, t) for t in ts] for i in range(3)])
        return out[:, :, 0], out[:, :, 1]


POINTING = [(1.0, 0, 45.0), (4.0, 0, -45.0), (7.0, 1, 45.0)]  # pitch up 45°, down to -45° (90° at 90 °/s), pan 45°


def pointed(artifacts, name, sample, duration=10.0, cfg=CFG, bounds=None, goals=POINTING, until_trip=False):
    """`guarded` with the compare scenario's base motion and no trajectory of its own, pointed to
    `goals` (with the design's bounds, or `bounds`); `until_trip`: also the error's peak up to the trip."""
    sc = rig_scenario(cfg, BASE.with_overrides(reference={"step": [], "sinusoid": []}, duration=duration), sample)
    ref = Moves(cfg, goals)
    art = artifacts[name.split("/")[1]]
    g = (LoopGuard(cfg["guard"], 1.0 / cfg["loop"]["rate_hz"], bounds or guard_bounds(cfg, art, name)), guard_fallback(cfg, ref))
    r = run(cfg, sc, Pipeline(cfg, name, art, reference=ref), duration, guard=g)
    trip = r.stats["guard_trip"]
    err = np.degrees(np.abs(r.attitude - r.reference))
    peak = float(err[r.t >= 0.05].max())
    if not until_trip:
        return trip, peak
    return trip, peak, float(err[(r.t >= 0.05) & (r.t <= (trip[0] if trip else np.inf))].max())


FAST = config_from_dict({"commands": {"max_rate_dps": 150.0, "max_accel_dps2": 1000.0}})  # a lab's quicker pointing


@pytest.mark.parametrize("name", ["mpc/hinf", "idmpc/mixed"])
def test_pointing_a_rig_inside_the_set_is_not_a_swing(artifacts, name):
    """The generator's fastest moves (the defaults, and 150 °/s at 1000 °/s²) on the nominal rig and
    the set's slow servos (0.55×, ζ 1.0): judged on the move bounds while the reference moves,
    neither loop trips. On the held bounds alone the pitch correction's rate trips every one of
    them 0.1–0.2 s into the first fast 45° move (52–54 °/s against 50–51), and the fallback, handed
    the gimbal mid-move, peaks at 8–10° where the double loop keeps it within 6°."""
    from gspd.daemon.loopguard import GuardBounds

    for cfg in (CFG, FAST):
        for sample in (rig(), rig(freq_scale=0.55, damping=1.0)):
            trip, peak = pointed(artifacts, name, sample, cfg=cfg)
            assert trip is None and peak < 6.5, (sample, trip, peak)
    b = guard_bounds(FAST, artifacts[name.split("/")[1]], name)
    held = GuardBounds(b.error, b.rate, b.source)
    trip, _ = pointed(artifacts, name, rig(), cfg=FAST, bounds=held)
    assert trip is not None and 1.0 < trip[0] < 1.5 and trip[1].startswith("pitch oscillating: band-passed correction rate"), trip


@pytest.mark.parametrize("name", ["mpc/hinf", "idmpc/mixed"])
def test_a_move_does_not_hide_a_swing(artifacts, name):
    """Far outside the set (60 ms of latency) the tuned loop swings while it is pointed 45° up at
    0.5 s: the error's bound does not move with the reference, and the guard takes the loop during
    the move, the error still within guard.max_error_deg. (The fallback, handed a gimbal under way
    on a rig that far out, peaks at 10–12° after; with the bounds of before this guard it peaked
    at 9–23°.)"""
    goals = [(0.5, 0, 45.0)]
    trip, peak, before = pointed(artifacts, name, rig(latency_s=0.060), duration=4.0, goals=goals, until_trip=True)
    assert trip is not None and 0.5 < trip[0] < 1.3 and "band-passed error" in trip[1], trip
    assert before < CFG["guard"]["max_error_deg"], (trip, before)


def test_the_fallback_runs_on_its_own_gains_not_the_pid_baselines():
    """[pid] is the comparison's PID, tuned for the set; the guard's fallback has guard.fallback_*:
    a [pid] that could hold nothing (kp 3) leaves the hand-over's PID as it was."""
    cfg = config_from_dict({"pid": {"kp": 3.0, "ki": 200.0, "kd": 0.0}})
    fb = guard_fallback(cfg)
    g = cfg["guard"]
    assert (fb.pid.kp, fb.pid.ki, fb.pid.kd) == (g["fallback_kp"], g["fallback_ki"], g["fallback_kd"])
    assert Pipeline(cfg, "pid").pid.kp == 3.0


def test_a_wild_pid_baseline_does_not_reach_the_hand_over(artifacts):
    cfg = config_from_dict({"pid": {"kp": 3.0, "ki": 200.0, "kd": 0.0}})
    t, peak = guarded(artifacts, "idmpc/mixed", rig(latency_s=0.060), duration=7.0, cfg=cfg)
    assert t is not None and peak < CFG["guard"]["max_error_deg"], (t, peak)


@pytest.mark.parametrize("sample", [rig(latency_s=0.020), rig(latency_s=0.025), rig(freq_scale=0.55)],
                         ids=["20 ms latency", "25 ms latency", "servos at 0.55x"])
def test_trips_before_the_swing_reaches_the_bound(artifacts, sample):
    """A loop that swings on these rigs: the estimator as fast as before `gspd tune` (the tuned loop
    holds on all three; the guard is for the loop nobody tuned for the rig it runs on). Its bounds
    come from its own nominal plant (it is unstable on every vertex of the set), and its roll
    correction chatters near 10 Hz on the lockstep rig from the start, which the linear model does
    not: the guard takes it over early."""
    t, peak = guarded(artifacts, "idmpc/mixed", sample, cfg=DETUNED)
    assert t is not None and peak < CFG["guard"]["max_error_deg"], (t, peak)
    assert math.isfinite(peak)


def test_design_bounds_scale_with_the_margin_are_capped_and_config_bounds_are_the_config(artifacts):
    art = artifacts["mixed"]
    b1 = guard_bounds(CFG, art, "idmpc/mixed")
    assert "capped" not in b1.source, b1.describe()  # the tuned loop's own bounds are under the caps
    b2 = guard_bounds(config_from_dict({"guard": {"margin": 3.0, "oscillation_deg": 45.0, "rate_dps": 1e5}}), art, "idmpc/mixed")
    assert np.allclose(np.array(b2.error), 2.0 * np.array(b1.error)) and np.allclose(np.array(b2.rate), 2.0 * np.array(b1.rate))
    assert all(math.radians(0.5) < x < math.radians(10.0) for x in b1.error), b1.describe()
    b4 = guard_bounds(config_from_dict({"guard": {"oscillation_deg": 1.0}}), art, "idmpc/mixed")
    assert b4.error == (math.radians(1.0),) * 3 and b4.rate == b1.rate and "3 of 6 capped" in b4.source
    b3 = guard_bounds(config_from_dict({"guard": {"bounds": "config", "oscillation_deg": 2.0, "rate_dps": 90.0}}), art, "idmpc/mixed")
    assert b3.error == (math.radians(2.0),) * 3 and b3.rate == (math.radians(90.0),) * 3


def test_a_bad_motion_file_names_guard_motion(artifacts, tmp_path):
    from gspd.tomlschema import ConfigError

    with pytest.raises(ConfigError, match="guard.motion.*no such file"):  # when the config loads
        config_from_dict({"guard": {"motion": str(tmp_path / "missing.toml")}})
    (tmp_path / "bad.toml").write_text("duration = -1\n")
    cfg = config_from_dict({"guard": {"motion": str(tmp_path / "bad.toml")}})
    with pytest.raises(ConfigError, match="guard.motion"):
        guard_bounds(cfg, artifacts["mixed"], "idmpc/mixed")


def test_a_motion_that_leaves_an_axis_still_gives_no_bound_there(artifacts, tmp_path):
    from gspd.design.errors import SynthesisError

    (tmp_path / "still.toml").write_text('name = "still"\nduration = 2.0\n[ahrs]\neuler_noise_deg = 0.0\ngyro_noise_dps_rthz = 0.0\n'
                                         '[[base.sinusoid]]\naxis = "pitch"\namplitude_deg = 2.0\nfrequency_hz = 1.0\n')
    cfg = config_from_dict({"guard": {"motion": str(tmp_path / "still.toml")}})
    with pytest.raises(SynthesisError, match="moves nothing on yaw, roll"):
        guard_bounds(cfg, artifacts["mixed"], "idmpc/mixed")


def test_a_loop_unstable_on_its_own_plant_has_no_bounds(artifacts):
    from gspd.design.errors import SynthesisError

    cfg = config_from_dict({"estimator": {"disturbance_accel": 5.0}, "mpc": {"q_error": 5e4}})
    with pytest.raises(SynthesisError, match="unstable on the config's own"):
        guard_bounds(cfg, artifacts["mixed"], "idmpc/mixed")


def test_missed_deadlines_keep_the_model_in_step(artifacts):
    """A loaded PC misses deadlines (tens a second on this VM's HIL runs): the rig goes a period on
    with the pulses it has. Coasting through them (`Pipeline.coast`: the estimator predicts on the
    held command, the clock moves on) keeps ID-MPC/H2-H∞ on the set's slow servos within 8.5° through
    the HIL pointing sequence with 60 missed periods a second; without it the model's servo falls a
    period behind the real one at each, the estimator reads that as base motion, and the loop
    reaches 11°, past guard.max_error_deg (the HIL test's trip: 2 of 22 runs before)."""
    sway = BASE.with_overrides(reference={"step": [], "sinusoid": []}, duration=14.0,
                               base={"sinusoid": [{"axis": "pitch", "amplitude_deg": 4.0, "frequency_hz": 1.2}], "noise": [], "step": []})
    goals = [(1.0, 0, 45.0), (4.0, 0, -45.0), (7.0, 1, 45.0), (10.0, 0, 0.0), (10.0, 1, 0.0)]
    missed = set(np.nonzero(np.random.default_rng(1).random(2800) < 60 / 200)[0].tolist())
    peak = {}
    for coast in (True, False):
        p = Pipeline(CFG, "idmpc/mixed", artifacts["mixed"], reference=Moves(CFG, goals))
        r = run(CFG, rig_scenario(CFG, sway, rig(freq_scale=0.55, damping=1.0)), p, 14.0, missed=missed, coast=coast)
        peak[coast] = float(np.degrees(np.abs(r.attitude - r.reference)[r.t > 0.05]).max())
        assert p.stats.coasted == (len(missed) if coast else 0)
    assert peak[True] < 8.5 and peak[False] > CFG["guard"]["max_error_deg"], peak


@pytest.mark.parametrize("off_at, off_s, tilt_at", [(5.0, 10.0, 8.0), (8.0, 8.0, 10.0), (3.0, 6.0, 5.0), (5.0, 5.0, 2.0)])
def test_the_loop_comes_back_after_the_servos_supply_was_off(artifacts, off_at, off_s, tilt_at):
    """The servos' supply (VS) off while the base sways by 4° and tilts by 10°: the loop's commands
    move nothing, the estimator reads them as base motion (tens of degrees), the guard hands the
    gimbal to the PID. Before, once the estimate was more than max_jump from the samples its gate
    rejected every one for good and the controllers acted on the estimate: on 3 of these 4 schedules
    the gimbal stayed at its travel stops, 50–54° RMS off, long after the supply was back. Now the
    controllers act on every sound sample and the estimate restarts from the samples (a resync):
    5 s after the supply is back the platform tracks at 0.5–0.55° RMS, as without the fault. Where
    the guard hands over 75 ms before the supply is back (5.0-5.0-2.0), the hand-over's own restart
    is the one the fallback needs: with the base's rate started at zero no resync follows (one did
    when it started at the gyro's)."""
    from sim.scenario import scenario_from_dict

    sc = scenario_from_dict({"base": {"sinusoid": [{"axis": "roll", "amplitude_deg": 4.0, "frequency_hz": 0.9}],
                                      "step": [{"axis": "pitch", "at": tilt_at, "amplitude_deg": 10.0, "rise_s": 1.0}]},
                             "faults": [{"at": off_at, "duration": off_s, "device": "servo", "kind": "unpowered"}]}, "vs-off")
    ref = reference_of(sc)
    art = artifacts["mixed"]
    g = (LoopGuard(CFG["guard"], 1.0 / CFG["loop"]["rate_hz"], guard_bounds(CFG, art, "idmpc/mixed")), guard_fallback(CFG, ref))
    r = run(CFG, sc, Pipeline(CFG, "idmpc/mixed", art, reference=ref), off_at + off_s + 10.0, guard=g)
    back = r.t > off_at + off_s + 5.0
    err = np.degrees(r.attitude - r.reference)[back][:, [0, 2]]  # pitch and roll (the base moves those)
    assert float(np.sqrt(np.mean(err ** 2))) < 0.8 and float(np.abs(err).max()) < 3.0, (np.sqrt(np.mean(err ** 2)), np.abs(err).max())
    trip_t = r.stats["guard_trip"][0]
    assert off_at <= trip_t <= off_at + off_s  # the fallback's estimate restarted from the sample at the hand-over
    # handed over longer than RESYNC_S before the supply is back, the fallback's estimate leaves the rig and must resync
    assert (1 if trip_t < off_at + off_s - RESYNC_S else 0) <= r.stats["estimator"].resyncs <= 5
    assert np.all(r.pulses >= 900) and np.all(r.pulses <= 2100)


@pytest.mark.parametrize("committed", [{"committed_axis_directions": 0x20}, {"committed_euler_order": 3},
                                       {"committed_axis_directions": 0x01}, {"committed_filter_mode": 0}])
def test_a_sensor_set_up_in_another_frame_is_read_in_gspds(artifacts, committed):
    """A YEI whose committed settings are not the factory's (another Euler order, negated or swapped
    axes: a lab's earlier use of the vendor's suite): the start-up sets gspd's, and the loop is the
    one it is on a factory-set sensor, to the last bit. Read as it was, the double loops swung by 36-44°
    RMS (up to 122°) on the compare scenario with the X axis negated; left in IMU mode (no orientation
    filter), ID-MPC/H2-H∞ by 11.5° RMS and the PID by 26.5° (4 s)."""
    def peak(scenario):
        ref = reference_of(scenario)
        r = run(CFG, scenario, Pipeline(CFG, "idmpc/mixed", artifacts["mixed"], reference=ref), 4.0)
        return float(np.degrees(np.abs(r.attitude - r.reference)[r.t >= 0.05].max()))

    assert peak(BASE.with_overrides(ahrs=committed)) == peak(BASE) < 5.0


@pytest.mark.parametrize("mount", [{"yaw_deg": 90.0}, {"roll_deg": 180.0}, {"yaw_deg": 30.0, "pitch_deg": -20.0, "roll_deg": 10.0}])
def test_a_sensor_mounted_turned_is_read_through_ahrs_mount(artifacts, mount):
    """A YEI turned on the platform (a quarter about the up axis, upside down, askew): with
    `ahrs.mount` saying so, the loop is the one it is on a sensor with the platform's axes (the noise
    differs: it is the sensor's); without, it turns the wrong servo (22-71° RMS on the compare
    scenario, every controller)."""
    def peak(cfg, scenario):
        ref = reference_of(scenario)
        r = run(cfg, scenario, Pipeline(cfg, "idmpc/mixed", artifacts["mixed"], reference=ref), 4.0)
        return float(np.degrees(np.abs(r.attitude - r.reference)[r.t >= 0.05].max()))

    mounted = BASE.with_overrides(ahrs={"mount": mount})
    told = config_from_dict({"ahrs": {"mount": mount}})
    assert told.design_fingerprint() == CFG.design_fingerprint()  # the same controller: the mount does not shape K
    aligned = peak(CFG, BASE)
    assert abs(peak(told, mounted) - aligned) < 0.3 and aligned < 5.0
    assert peak(CFG, mounted) > 20.0
