"""The loop guard's bounds from the design: per axis, the worst the loop does inside the uncertainty set.

A guard set by hand either trips on rigs the loop handles (1.5° tripped it on 5 % of the set's rigs,
on the slow, late corner that rings without swinging) or lets a real swing grow. Here the whole
double loop (`gspd.design.wholeloop`: estimator, MPC law, inner K, servo, delays), started as the
daemon starts it, runs the base motion and trajectory of `guard.motion` on the config's own plant
and on every vertex of `[uncertainty]` where it is stable, with what the AHRS adds to what the loop
sees (`wholeloop.Sensing`: the scenario's angle and gyro noise at the set's largest `noise_scale`,
and the 250 Hz samples' age spread over the 5 ms ticks), level and with the camera pitched to the
widest of `uncertainty.operating_pitch_deg` either way (`wholeloop.pitched`: there the base's roll
reaches yaw by tan P and roll by 1/cos P; level-only bounds tripped MPC/H∞ at the compare
scenario's bump on a nominal rig pitched 45° down). The guard's own statistics
(`gspd.daemon.loopguard.peak_levels`) of the attitude error and of the correction's rate, worst
over those plants and pitches, times `guard.margin`, are the bounds, capped at
`guard.oscillation_deg` and `guard.rate_dps` (a loop whose own level inside the set is more than
those swings already). A loop that goes beyond them does worse than anywhere in the set it was
verified on. The linear model leaves out the axes' coupling beyond that, the dead band, the slew
and travel limits, and the servo's motion within a tick that the 250 Hz samples catch at varying
phase: on vibration alone it matched the lockstep rig for the estimator of before the last tuning
(0.47° against 0.475° RMS) and under-rated one 50× faster by 28 % (0.56° against 0.78°). The
margin is for those.
"""

from __future__ import annotations

import json

import numpy as np

from ..config import AXES, Config
from ..daemon.loopguard import GuardBounds, config_bounds, peak_levels, rates
from ..tomlschema import ConfigError
from . import wholeloop as wl
from .errors import SynthesisError


def motion(cfg: Config) -> tuple[np.ndarray, np.ndarray, dict, str]:
    """`guard.motion`'s base attitude and reference (`wholeloop.scenario_motion`, one tick of the
    loop apart), its AHRS table, and its name for the bounds' source."""
    from sim.scenario import SCENARIO_DIR, load_scenario

    name = cfg["guard"]["motion"]
    path = cfg.path_of(name) if name else SCENARIO_DIR / "compare.toml"
    try:
        sc = load_scenario(path)
    except ConfigError as exc:
        raise ConfigError(cfg.source, "guard.motion", str(exc)) from None
    except OSError as exc:
        raise ConfigError(cfg.source, "guard.motion", f"{path}: {exc.strerror}") from None
    dt = 1.0 / cfg["loop"]["rate_hz"]
    if int(round(sc["duration"] / dt)) < 2:
        raise ConfigError(cfg.source, "guard.motion", f"{path}: duration {sc['duration']} s is under two ticks")
    b, r = wl.scenario_motion(sc, dt)
    return b, r, sc["ahrs"], sc["name"]


def quiet_levels(cfg: Config, artifact, configuration: str) -> dict:
    """Per axis: the guard's error and correction-rate levels (rad, rad/s), worst over the config's
    plant and the set's stable vertices, on `guard.motion` level and pitched to the widest of
    `uncertainty.operating_pitch_deg` either way; and how many vertices were unstable."""
    base, ref, ahrs, name = motion(cfg)
    dt = 1.0 / cfg["loop"]["rate_hz"]
    cs = wl.controllers(cfg, artifact, id_weights=configuration.startswith("idmpc"))
    sensing = wl.Sensing.of(cfg, ahrs, max(cfg["uncertainty"]["noise_scale"]))
    rng = np.random.default_rng(0)
    widest = max(abs(x) for x in cfg["uncertainty"]["operating_pitch_deg"])
    # level, and pitched to the set's widest either way, where the base's roll reaches yaw and roll
    moved = [wl.pitched(base, ref, off) for off in sorted({0.0, widest, -widest})]
    out: dict = {"motion": name, "axes": {}}
    for i, (axis, c) in enumerate(zip(AXES, cs)):
        nominal = wl.nominal_plant(cfg, axis)
        if not wl.stable(c, nominal):
            raise SynthesisError(f"{configuration}: the whole double loop is unstable on the config's own {axis} plant: "
                                 "the loop guard has no quiet level to take its bounds from (redesign, or guard.bounds = \"config\")")
        verts = wl.vertex_plants(cfg, axis)
        plants = [nominal] + [p for p in verts if wl.stable(c, p)]
        err = rate = 0.0
        for b in moved:
            w = b[:, i] - ref[:, i]  # a reference: a base moved the other way
            for p in plants:
                e, u = wl.sensed_response(c, p, w, ref[:, i], sensing, rng.standard_normal((2, len(w))))
                lv = peak_levels(np.column_stack([e, rates(u - ref[:, i], dt)]), cfg["guard"], dt)
                err, rate = max(err, float(lv[0])), max(rate, float(lv[1]))
        out["axes"][axis] = {"error": err, "rate": rate, "vertices": len(verts), "unstable_vertices": len(verts) + 1 - len(plants)}
    return out


def _bounds(cfg: Config, artifact, configuration: str) -> GuardBounds:
    g = cfg["guard"]
    if g["bounds"] == "config":
        return config_bounds(g)
    q = quiet_levels(cfg, artifact, configuration)
    still = [a for a in AXES if not (q["axes"][a]["error"] > 0 and q["axes"][a]["rate"] > 0)]
    if still:
        raise SynthesisError(f"guard.motion ({q['motion']}) moves nothing on {', '.join(still)} and its AHRS has no noise: "
                             "no level to take the loop guard's bounds from there (give it motion or noise, or guard.bounds = \"config\")")
    m, cap = g["margin"], config_bounds(g)
    e = tuple(min(m * q["axes"][a]["error"], c) for a, c in zip(AXES, cap.error))
    r = tuple(min(m * q["axes"][a]["rate"], c) for a, c in zip(AXES, cap.rate))
    skipped = sum(q["axes"][a]["unstable_vertices"] for a in AXES)
    capped = sum(x == c for x, c in zip(e + r, cap.error + cap.rate))
    note = (f"; {skipped} unstable vertices left out" if skipped else "") + \
        (f"; {capped} of 6 capped at guard.oscillation_deg / rate_dps" if capped else "")
    return GuardBounds(e, r, f"design: {m:g} × the worst on {q['motion']} over the set{note}")


_CACHE: dict[str, GuardBounds] = {}


def guard_bounds(cfg: Config, artifact, configuration: str) -> GuardBounds:
    """The bounds the guard watches `configuration` (a double loop) with; computed once per config,
    artifact and configuration in a process (a campaign runs thousands of guarded rigs)."""
    key = json.dumps([cfg.raw, cfg.source, artifact.fingerprint, artifact.meta.get("kind"), configuration],
                     sort_keys=True, default=str)  # the fingerprint names the design (its config and gain)
    if key not in _CACHE:
        _CACHE[key] = _bounds(cfg, artifact, configuration)
    return _CACHE[key]

