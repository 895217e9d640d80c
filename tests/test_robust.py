"""The uncertainty set and the robustness campaign (`gspd bench robust`)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from gspd.config import AXES, config_from_dict, load_config
from gspd.robust import PARAMS, campaign, corner_rigs, describe_rig, rig_scenario, sample_rigs, stable
from gspd.tomlschema import ConfigError
from sim.scenario import SCENARIO_DIR, load_scenario

CFG = load_config()


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 60), st.integers(0, 2**31))
def test_latin_hypercube_rigs_stay_in_the_set_and_cover_each_range(n, seed):
    rigs = sample_rigs(CFG, n, seed)
    assert len(rigs) == n
    for name, per_axis in PARAMS:
        lo, hi = CFG["uncertainty"][name]
        vals = np.array([list(r[name].values()) if per_axis else [r[name]] for r in rigs]).T
        for v in vals:  # one stratum of width (hi - lo)/n per sample: every n-th of the range is hit once
            assert np.all((v >= lo) & (v <= hi))
            strata = np.floor((v - lo) / (hi - lo) * n).clip(0, n - 1)
            assert len(set(strata)) == n


def test_a_sampled_rig_is_the_plant_of_the_scenario():
    base = load_scenario(SCENARIO_DIR / "compare.toml")
    rig = sample_rigs(CFG, 1, 7)[0]
    sc = rig_scenario(CFG, base, rig)
    for a in AXES:
        assert sc["servos"][a]["natural_freq_hz"] == pytest.approx(CFG["servos"][a]["natural_freq_hz"] * rig["servo_freq_scale"][a])
        assert sc["servos"][a]["damping"] == pytest.approx(rig["servo_damping"][a])
        assert sc["servos"][a]["slew_deg_s"] == pytest.approx(CFG["servos"][a]["slew_deg_s"] * rig["slew_scale"][a])
    assert sc["ahrs"]["latency_s"] == pytest.approx(rig["ahrs_latency_s"] + rig["extra_delay_s"])
    assert sc["ahrs"]["euler_noise_deg"] == pytest.approx(base["ahrs"]["euler_noise_deg"] * rig["noise_scale"])
    steps = sc["reference"]["step"]
    assert steps[-1]["amplitude_deg"] == pytest.approx(rig["operating_pitch_deg"]) and len(steps) == len(base["reference"]["step"]) + 1
    assert base["servos"]["pitch"]["natural_freq_hz"] == 7.2  # the campaign's base scenario is not changed


def test_the_servos_turn_per_us_is_drawn_only_when_the_set_has_a_range():
    """uncertainty.servo_scale at its default point adds no dimension to the hypercube, so the rigs
    are the ones drawn before it existed; with a range each axis draws its own, the scenario's servo
    takes it as fewer µs per rad, and the corners double."""
    from scipy.stats import qmc

    rigs = sample_rigs(CFG, 20, 1)
    u = qmc.LatinHypercube(d=sum(3 if per_axis else 1 for _, per_axis in PARAMS), seed=1).random(20)
    lo, hi = CFG["uncertainty"]["servo_freq_scale"]
    assert [r["servo_freq_scale"]["pitch"] for r in rigs] == pytest.approx(list(lo + (hi - lo) * u[:, 0]))
    assert all(r["servo_scale"] == dict.fromkeys(AXES, 1.0) for r in rigs) and len(corner_rigs(CFG)) == 32
    wide = config_from_dict({"uncertainty": {"servo_scale": [0.85, 1.15]}})
    rigs = sample_rigs(wide, 20, 1)
    for a in AXES:
        v = [r["servo_scale"][a] for r in rigs]
        assert 0.85 <= min(v) < 0.9 and 1.1 < max(v) <= 1.15
    assert len(corner_rigs(wide)) == 64 and {c["servo_scale"]["yaw"] for c in corner_rigs(wide)} == {0.85, 1.15}
    sc = rig_scenario(wide, load_scenario(SCENARIO_DIR / "compare.toml"), rigs[0])
    for a in AXES:
        assert sc["servos"][a]["us_per_rad"] == pytest.approx(CFG["servos"][a]["us_per_rad"] / rigs[0]["servo_scale"][a])
    assert "turn " in describe_rig(rigs[0]) and "turn " not in describe_rig(sample_rigs(CFG, 1, 1)[0])


def test_stability_judges_growth_and_size():
    t = np.linspace(0, 10, 2000)
    assert stable(2.0 * np.sin(6 * t))
    assert not stable(np.exp(0.3 * t) * np.sin(6 * t))  # a growing oscillation
    assert not stable(np.full_like(t, 50.0))
    assert not stable(np.where(t > 5, math.nan, 0.0))


@pytest.mark.parametrize("key,value", [("servo_damping", [1.0, 0.4]), ("noise_scale", [1.0]), ("slew_scale", [0.01, 1.0])])
def test_a_bad_uncertainty_set_is_a_config_error_naming_the_key(key, value):
    with pytest.raises(ConfigError, match=f"uncertainty.{key}"):
        config_from_dict({"uncertainty": {key: value}})


@pytest.mark.design
def test_a_small_campaign_runs_every_configuration_and_is_seeded(tmp_path):
    """Two rigs, 3 s each, one worker: every configuration on each, the same figures twice."""
    sc = load_scenario(SCENARIO_DIR / "compare.toml")
    a = campaign(CFG, sc, samples=2, workers=2, seed=3, duration=3.0, workdir=tmp_path, progress=False, log=lambda s: None)
    assert len(a.results) == 2 and all(len(r) == 6 for r in a.results)
    s = a.summary()
    assert s["pid"]["ratio_to_pid_median"] == 1.0 and "meets_issue_10" in s["idmpc/mixed"]
    assert all(r["pulses_in_limits"] for r in s.values())
    b = campaign(CFG, sc, samples=2, workers=1, seed=3, duration=3.0, workdir=tmp_path, progress=False, log=lambda s: None)
    assert [r["idmpc/mixed"]["tracking_rms"] for r in a.results] == [r["idmpc/mixed"]["tracking_rms"] for r in b.results]


@pytest.mark.design
def test_a_guarded_campaign_hands_a_swinging_loop_to_the_pid(tmp_path):
    """--guarded: a double loop with the knobs of before `gspd tune`, on a rig it was not tuned for (slow servos, 16 ms, pitched 40°): the guard trips and keeps the double loop's error
    under guard.max_error_deg; the PID rows never have a guard."""
    from gspd.robust import run_one
    from gspd.bench import design_artifacts

    from gspd.design.tune import BEFORE

    detuned = config_from_dict(BEFORE)
    arts = design_artifacts(detuned, tmp_path)
    base = load_scenario(SCENARIO_DIR / "compare.toml")
    bad = {"servo_freq_scale": dict.fromkeys(AXES, 0.6), "servo_damping": dict.fromkeys(AXES, 0.5), "slew_scale": dict.fromkeys(AXES, 1.0),
           "ahrs_latency_s": 0.016, "extra_delay_s": 0.0, "noise_scale": 1.0, "operating_pitch_deg": 40.0}
    sc = rig_scenario(detuned, base, bad)
    free = run_one(detuned, sc, "idmpc/mixed", arts["mixed"], 6.0)
    held = run_one(detuned, sc, "idmpc/mixed", arts["mixed"], 6.0, guarded=True)
    assert free["guard_trip_s"] is None and free["tracking_max"] > detuned["guard"]["max_error_deg"]
    assert held["guard_trip_s"] is not None and held["tracking_max"] < detuned["guard"]["max_error_deg"]
    assert run_one(detuned, sc, "pid", None, 3.0, guarded=True)["guard_trip_s"] is None


def test_a_campaign_on_a_dask_cluster_gives_the_local_figures(tmp_path):
    """--scheduler: the same tasks on a dask.distributed LocalCluster, the same numbers."""
    distributed = pytest.importorskip("distributed")
    sc = load_scenario(SCENARIO_DIR / "compare.toml")
    local = campaign(CFG, sc, samples=1, workers=1, seed=5, duration=2.0, workdir=tmp_path, progress=False, log=lambda s: None)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        remote = campaign(CFG, sc, samples=1, workers=1, seed=5, duration=2.0, workdir=tmp_path, progress=False,
                          log=lambda s: None, scheduler=cluster.scheduler_address)
    assert remote.results == local.results


@pytest.mark.cli
def test_an_unreachable_scheduler_is_one_line_naming_the_address():
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    addr = f"tcp://127.0.0.1:{port}"
    p = subprocess.run([sys.executable, "-m", "gspd", "bench", "robust", "--samples", "1", "--scheduler", addr, "--no-progress"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 69, p.stderr
    assert addr in p.stderr and "Traceback" not in p.stderr and p.stderr.strip().count("\n") == 0


def test_the_corners_are_the_ends_of_the_set_and_each_once():
    """corner_rigs: every combination of the ends of servo speed, damping, delay, noise and pitch (32
    with the defaults), every axis alike, the slew at its slower end; a point interval has one end."""
    corners = corner_rigs(CFG)
    unc = CFG["uncertainty"]
    assert len(corners) == 32 and len({describe_rig(r) for r in corners}) == 32
    for r in corners:
        for name, per_axis in PARAMS:
            vals = set(r[name].values()) if per_axis else {r[name]}
            assert len(vals) == 1 and vals.pop() in unc[name]
        assert set(r["slew_scale"].values()) == {unc["slew_scale"][0]}
        assert (r["ahrs_latency_s"] == unc["ahrs_latency_s"][1]) == (r["extra_delay_s"] == unc["extra_delay_s"][1])
    assert sum(r["servo_freq_scale"]["pitch"] == unc["servo_freq_scale"][0] for r in corners) == 16
    point = config_from_dict({"uncertainty": {"servo_damping": [0.8, 0.8], "noise_scale": [1.0, 1.0], "operating_pitch_deg": [0.0, 0.0]}})
    assert len(corner_rigs(point)) == 4


@pytest.mark.design
def test_bench_robust_runs_the_corners_in_a_table_of_their_own(tmp_path):
    """`--corners`: the set's corners (two, on a set that is a point but for the pitch) after the
    samples, each for the scenario's whole duration, printed and written apart from the samples."""
    import json
    import subprocess
    import sys

    (tmp_path / "set.toml").write_text(
        "[uncertainty]\nservo_freq_scale = [1.0, 1.0]\nservo_damping = [0.8, 0.8]\nslew_scale = [1.0, 1.0]\n"
        "ahrs_latency_s = [0.004, 0.004]\nextra_delay_s = [0.0, 0.0]\nnoise_scale = [1.0, 1.0]\noperating_pitch_deg = [-10.0, 10.0]\n")
    text = (SCENARIO_DIR / "compare.toml").read_text().replace("duration = 20.0", "duration = 3.0")
    assert "duration = 3.0" in text
    (tmp_path / "short.toml").write_text(text)
    out = tmp_path / "r.json"
    p = subprocess.run([sys.executable, "-m", "gspd", "bench", "robust", "--config", str(tmp_path / "set.toml"), "--scenario",
                        str(tmp_path / "short.toml"), "--samples", "1", "--duration", "2", "--corners", "--workers", "2",
                        "--no-progress", "--workdir", str(tmp_path), "--json", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert "the set's 2 corners, 3 s each" in p.stdout, p.stdout
    table = p.stdout.split("(a double loop holds them")[1]
    assert all(name in table for name in ("pid", "idmpc/mixed", "mpc/hinf")), table
    assert ("pitch -10°" in table or "pitch +10°" in table) and ("holds" in table or "fails" in table), table
    doc = json.loads(out.read_text())
    assert doc["samples"] == 1 and len(doc["rigs"]) == 1
    assert doc["corners"]["duration_s"] == 3.0 and len(doc["corners"]["rigs"]) == 2
    assert {r["rig"]["operating_pitch_deg"] for r in doc["corners"]["rigs"]} == {-10.0, 10.0}
    assert "holds" in doc["corners"]["summary"]["idmpc/mixed"] and "meets_issue_10" not in doc["corners"]["summary"]["idmpc/mixed"]


def test_the_sampled_rigs_time_is_told_apart_from_the_corners(monkeypatch, tmp_path):
    """The campaign's time for its sampled rigs (issue 10's figure) ends with their last run; the
    corners' runs, queued after them, are in the total only. Runs faked: one clock tick each."""
    import gspd.robust as robust

    ticks = iter(range(10_000))
    monkeypatch.setattr(robust.time, "perf_counter", lambda: float(next(ticks)))
    order = []

    def fake(tasks, workers, scheduler, fn=None):
        for t in tasks:
            order.append(t[0])
            next(ticks)  # the run takes one tick
            yield t[0], t[1], {}, 1.0

    monkeypatch.setattr(robust, "_results", fake)
    c = campaign(CFG, load_scenario(SCENARIO_DIR / "compare.toml"), samples=3, workers=2, seed=1, duration=2.0,
                 workdir=tmp_path, progress=False, controllers={"mixed": None, "hinf": None}, corners=True)
    runs = 3 * len(c.results[0])
    assert order[:runs] == sorted(order[:runs]) and set(order[runs:]) == set(range(3, 3 + len(c.corners)))
    # the clock read after the last sampled run: its runs' ticks (and the reading's own); the total, every run's
    assert runs <= c.sampled_wall_s < runs + 2 and c.wall_s >= len(order) == runs + 6 * len(c.corners)
