"""The inner loop's gain schedule on pitch: the frozen checks on a pitch grid, the design's refusal,
the daemon's range check, and a lockstep sweep of the pitch target through ±60°."""

import subprocess
import sys

import control
import numpy as np
import pytest

from gspd.closedloop import pulses_in_limits, reference_of, run
from gspd.config import AXES, config_from_dict
from gspd.control.pipeline import Pipeline
from gspd.design import schedule
from gspd.design.artifact import ArtifactError, artifact_for, write_artifact
from gspd.pitch_sweep import DOUBLE, fixed_of, high_pitch_rms, summary, sweep_scenario, verdicts, wide_pitch
from gspd.robust import corner_rigs, rig_scenario
from sim.scenario import SCENARIO_DIR, load_scenario

# The pitch servo's pulse range must reach ±60° and the base's sway on top (±54° at 900–2100 µs).
CFG, _ = wide_pitch(config_from_dict({}), 60.0)
WIDE = {"servos": {"pitch": {"pulse_min_us": 500.0, "pulse_max_us": 2500.0}}}
FIXED = fixed_of(CFG)  # at operating pitch 0 the fixed design's K is the same


def test_the_grid_has_its_points_and_midpoints():
    g = schedule.grid(config_from_dict({"design": {"schedule_pitch_deg": 60.0, "schedule_step_deg": 15.0}}))
    assert [p for p, mid in g if not mid] == [-60.0, -45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0, 60.0]
    assert [p for p, mid in g if mid] == [-52.5, -37.5, -22.5, -7.5, 7.5, 22.5, 37.5, 52.5]
    g = schedule.grid(config_from_dict({"design": {"schedule_pitch_deg": 50.0, "schedule_step_deg": 20.0}}))
    assert [p for p, mid in g if not mid][-1] == 50.0 and len(g) == 13  # ceil(50/20) = 3 steps a side
    assert schedule.grid(config_from_dict({"design": {"schedule_pitch_deg": 0.0}})) == [(0.0, False)]


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    from gspd.bench import design_artifacts

    return design_artifacts(CFG, tmp_path_factory.mktemp("schedule"))


def _K(art) -> control.StateSpace:
    return control.ss(art.A, art.B, art.C, art.D, art.dt)


@pytest.mark.design
def test_the_artifact_carries_the_check_gspd_design_prints(artifacts):
    sched = artifacts["mixed"].meta["design"]["schedule"]
    assert sched["stable"] and sched["range_deg"] == 60.0 and len(sched["points"]) == 17
    assert "17/17 hold" in schedule.describe(sched)


@pytest.mark.design
def test_frozen_loops_hold_over_the_grid_with_the_schedule_and_not_without(artifacts):
    """With the decoupler's law every frozen loop is the level one (the roll axis's gain stays 1, the
    mismatched servos couple roll into yaw only); the fixed design's roll gain grows as 1/cos θ and
    its whole loop leaves the unit circle on the set's slow-servo vertices from about 20°."""
    s = schedule.check(CFG, _K(artifacts["mixed"]))
    assert s["stable"] and len(s["points"]) == 17 and s["failed_deg"] == []
    assert all(r["roll_gain"] == 1.0 for r in s["points"])
    assert all(all(r["inner_stable"].values()) for r in s["points"])
    assert s["worst_disturbance_hinf"] < 1.1 * s["level_disturbance_hinf"]
    f = schedule.check(FIXED, _K(artifacts["mixed"]))
    assert not f["stable"] and 0.0 < schedule.holds_to(f) < 45.0
    assert all(p in f["failed_deg"] for p in (-60.0, -45.0, 45.0, 60.0))
    at60 = next(r for r in f["points"] if r["pitch_deg"] == 60.0)
    assert at60["roll_gain"] == pytest.approx(2.0) and at60["whole_roll_worst_radius"] > 1.0
    msg = schedule.refusal(f)
    assert "design.schedule_pitch_deg" in msg and "controller.decouple = true" in msg


@pytest.mark.design
def test_the_daemon_refuses_commands_that_point_beyond_the_verified_range(artifacts, tmp_path):
    art = artifacts["mixed"]
    summary = dict(art.meta["design"])
    for verified, limit, ok in ((60.0, 60.0, True), (30.0, 45.0, False)):
        summary["schedule"] = {**summary["schedule"], "range_deg": verified}
        cfg = config_from_dict({**WIDE, "controller": {"artifact": str(tmp_path / "c.json"), "configuration": "idmpc/mixed"},
                                "commands": {"enabled": True, "pitch_limit_deg": limit}})
        summary["whole_loop"] = {"keys": cfg.loop_keys()}  # as `gspd design` records it
        write_artifact(tmp_path / "c.json", _K(art), fingerprint=cfg.design_fingerprint(), rig=cfg["rig"]["name"],
                       kind="mixed", summary=summary)
        if ok:
            assert artifact_for(cfg) is not None
        else:
            with pytest.raises(ArtifactError, match=r"commands.pitch_limit_deg = 45 .*±30°.*design.schedule_pitch_deg"):
                artifact_for(cfg)


@pytest.mark.cli
def test_design_refuses_a_fixed_design_over_a_pitch_range_it_does_not_hold(tmp_path):
    cfg = tmp_path / "fixed.toml"
    cfg.write_text("[controller]\ndecouple = false\n[verify]\nsamples = 2\n")
    out = tmp_path / "c.json"
    p = subprocess.run([sys.executable, "-m", "gspd", "design", "--config", str(cfg), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 65, p.stderr
    assert "Traceback" not in p.stderr and not out.exists()
    last = p.stderr.strip().splitlines()[-1]
    assert "frozen loop is unstable at pitch" in last and "design.schedule_pitch_deg ≤" in last, last


def corner(freq_scale: float, damping: float, delay_s: float) -> dict:
    """A rig of the uncertainty set (gspd.robust's sample format), level: the sweep moves the pitch."""
    return {"servo_freq_scale": dict.fromkeys(AXES, freq_scale), "servo_damping": dict.fromkeys(AXES, damping),
            "slew_scale": dict.fromkeys(AXES, 1.0), "ahrs_latency_s": delay_s, "extra_delay_s": 0.0, "noise_scale": 1.0,
            "operating_pitch_deg": 0.0}


@pytest.mark.design
@pytest.mark.parametrize("name", ["idmpc/mixed", "mpc/hinf"])
def test_a_pitch_sweep_to_60_deg_holds_with_the_schedule_where_the_fixed_design_swings(artifacts, name):
    """Lockstep, ±60°. On the compare scenario's plant the scheduled double loop tracks within 2° RMS
    at |pitch| ≥ 45° (yaw and roll read the servo's error through 1/cos θ there: about 1.7× level),
    within what separates them level (before the Euler-rate fix: 1.5× the PID). The fixed design's roll gain grows as
    1/cos θ: on this plant that helps it, on the set's slow, late corner it swings by tens of
    degrees, where the schedule holds, under 0.7× its RMS (docs/control.md § Gains scheduled on pitch)."""
    art = artifacts[name.split("/")[1]]
    base = load_scenario(SCENARIO_DIR / "compare.toml")
    sc = sweep_scenario(base)
    ref = reference_of(sc)
    sched = run(CFG, sc, Pipeline(CFG, name, art, reference=ref), sc["duration"])
    pid = run(CFG, sc, Pipeline(CFG, "pid", reference=ref), sc["duration"])
    (s, s_axes, _), (p, _, _) = high_pitch_rms(sched), high_pitch_rms(pid)
    assert pulses_in_limits(sched, CFG)
    assert s < 2.0 and s <= 1.25 * p, (s, p, s_axes)  # level, MPC/H∞ is 1.2× the PID, ID-MPC/H2-H∞ 1.0×
    assert np.degrees(np.abs(sched.attitude - sched.reference)[sched.t > 1.0]).max() < 10.0
    sc = rig_scenario(CFG, sweep_scenario(base), corner(0.55, 0.4, 0.021))  # 5 Hz servos, 21 ms more delay
    ref = reference_of(sc)
    sched = run(CFG, sc, Pipeline(CFG, name, art, reference=ref), sc["duration"])
    fixed = run(FIXED, sc, Pipeline(FIXED, name, art, reference=ref), sc["duration"])
    (s, _, s_peak), (f, _, f_peak) = high_pitch_rms(sched), high_pitch_rms(fixed)
    assert pulses_in_limits(sched, CFG) and pulses_in_limits(fixed, FIXED)
    assert f_peak > 20.0 and s_peak < 10.0, (f_peak, s_peak)
    assert s < 2.5 and s <= 0.7 * f, (s, f)


def _campaign(sched: list[float], fixed: list[float], fixed_peaks: list[float]) -> dict:
    """A `gspd bench pitch` campaign's results, the nominal rig first, every double loop alike."""
    def m(rms: float, peak: float) -> dict:
        return {"rms": rms, "peak": peak, "pulses_in_limits": True}
    labels = ["pid"] + [f"{n} {k}" for n in DOUBLE for k in ("scheduled", "fixed")]
    rigs = []
    for s, f, fp in zip(sched, fixed, fixed_peaks):
        rigs.append({"pid": m(1.2, 5.0), **{f"{n} scheduled": m(s, 4.0) for n in DOUBLE},
                     **{f"{n} fixed": m(f, fp) for n in DOUBLE}})
    return {"nominal": rigs[0], "sampled": rigs[1:], "labels": labels}


def test_the_pitch_bench_judges_the_schedule_over_the_set_and_says_where_it_loses():
    """Worst rig and pooled RMS ÷ the fixed design's, per-rig median and count, and the nominal plant's:
    a fixed design that swings on one rig of four loses over the set while it wins on the others."""
    s = summary(_campaign([0.9, 0.9, 1.0, 0.9], [0.8, 0.8, 6.0, 0.8], [3.0, 3.0, 30.0, 3.0]))
    r = s["idmpc/mixed scheduled"]["ratio_to_fixed"]
    assert r["nominal_rms"] == pytest.approx(0.9 / 0.8)
    assert r["worst_rms"] == pytest.approx(1.0 / 6.0)
    assert r["pooled_rms"] == pytest.approx(np.sqrt((3 * 0.81 + 1.0) / (3 * 0.64 + 36.0)))
    assert r["per_rig"] == {"median": pytest.approx(0.9 / 0.8), "min": pytest.approx(1 / 6), "max": pytest.approx(0.9 / 0.8),
                            "at_most_target": 1, "rigs": 4}
    assert s["idmpc/mixed fixed"]["swung"] == 1 and s["idmpc/mixed scheduled"]["swung"] == 0
    line = verdicts(s)[0]
    assert line.startswith("idmpc/mixed: over the set, scheduled ÷ fixed 0.17 worst") and "(≤ 0.7;" in line
    assert "≤ 0.7 on 1/4" in line and "1.12 on the nominal plant" in line
    # the corners count only where asked; the sweep's corners are the campaign's without their pitch
    level = corner_rigs(CFG, pitch_deg=0.0)
    assert len(level) == len(corner_rigs(CFG)) // 2 == 16 and {r["operating_pitch_deg"] for r in level} == {0.0}
    c = _campaign([0.9] * 4, [0.8] * 4, [3.0] * 4)
    c["corners"] = _campaign([0.9, 1.5], [0.8, 9.0], [3.0, 40.0])["sampled"]
    assert summary(c)["idmpc/mixed fixed"]["rigs"] == 4 and summary(c)["idmpc/mixed fixed"]["swung"] == 0
    s = summary(c, with_corners=True)
    assert s["idmpc/mixed fixed"]["rigs"] == 5 and s["idmpc/mixed fixed"]["swung"] == 1
    assert s["idmpc/mixed scheduled"]["ratio_to_fixed"]["worst_rms"] == pytest.approx(1.5 / 9.0)
    # where the fixed design never swings the schedule's worst rig is no better: not ≤ 0.7
    line = verdicts(summary(_campaign([0.9] * 4, [0.8] * 4, [3.0] * 4)))[0]
    assert "(not ≤ 0.7;" in line and "swung 0/4 against the fixed design's 0/4" in line
