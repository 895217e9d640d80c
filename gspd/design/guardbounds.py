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

A pointing command moves the reference at up to `commands.max_rate_dps` and `max_accel_dps2`, and
its accelerations drive the correction as the base does: a 45° move took the pitch correction's
rate past its bound on the compare scenario alone, on rigs inside the set. So the loop also runs
the reference generator's moves alone (`MOVES`, noise-free: the loop is linear, and the level of a
sum is at most the sum of the levels), and the bounds are per axis the scenario's level plus the
moves': the moves at `guard.move_dps` (which the guard does not see as moves) at all times, and on
the correction's rate the fastest moves' while the axis's reference moves faster than `guard.move_dps`
and for `settle_s` after (until their tail is down to the slow moves' level). The error's bound
does not take the fast moves: the model sees a move as a base moved the other way, without the
MPC's preview of the reference, and over-rates the error it leaves (2.4° band-passed alone, where
the lockstep loop's stays under its held bound of 2.5° on pitch through the generator's fastest
moves, on the nominal rig and the set's slow corners).
"""

from __future__ import annotations

import json
import math

import numpy as np

from ..config import AXES, Config
from ..daemon.loopguard import GuardBounds, config_bounds, peak_levels, rates, window_levels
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


# Distances × v²/a: triangles (their 2a turn mid-way) to trapezoids whose ends the window sees apart.
# With the defaults the levels peak at 1× (error) and 4× (rate); ¼× came 40 % under them, and the
# slow moves' 1× and 4× 60 % under their 16×.
MOVES = (0.5, 1.0, 2.0, 4.0)
SLOW = (16.0, 64.0)  # the same at guard.move_dps, whose v²/a is small
LEAD_S, TAIL_S = 0.5, 5.0  # rest before a move, and after it: the slow, lightly damped vertices ring for 2–3 s


def moves(vmax: float, amax: float, multiples, dt: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The reference generator's moves from rest to rest (`gspd.control.reference.Profile`, rad and
    rad/s a tick) over `multiples` × vmax²/amax, each `LEAD_S` after rest and `TAIL_S` past its end."""
    from ..control.reference import Profile

    out = []
    for m in multiples:
        prof = Profile.plan(LEAD_S, 0.0, 0.0, m * vmax * vmax / amax, vmax, amax)
        t = dt * np.arange(int(round((LEAD_S + prof.duration + TAIL_S) / dt)))
        pr = np.array([prof.at(x) if x >= LEAD_S else (0.0, 0.0) for x in t])
        out.append((pr[:, 0], pr[:, 1]))
    return out


def move_levels(cfg: Config, c, plants) -> dict:
    """One axis's loop `c` on `plants`, on the generator's moves alone: the worst level (error rad,
    rate rad/s) of the moves at `guard.move_dps` (`slow`) and at the commands' limits (`fast`), and
    how long after a fast move its rate level stays above the slow ones' (`settle_s`; `unsettled`:
    still above them `TAIL_S` after a move, which then bounds `settle_s`)."""
    g, cmd = cfg["guard"], cfg["commands"]
    dt = 1.0 / cfg["loop"]["rate_hz"]
    watch = {**g, "arm_s": 0.0}  # a move comes at any time after the arming
    vmax, amax = math.radians(cmd["max_rate_dps"]), math.radians(cmd["max_accel_dps2"])
    thr = math.radians(g["move_dps"])

    def levels(profiles):
        for r, rd in profiles:
            for p in plants:
                e, u = wl.response(c, p, -r, started=True)  # a reference: a base moved the other way
                yield rd, window_levels(np.column_stack([e, rates(u - r, dt)]), watch, dt)

    slow = np.zeros(2)
    for _, lv in levels(moves(min(thr, vmax), amax, SLOW, dt)):
        slow = np.maximum(slow, lv.max(axis=0))
    fast, settle, unsettled = np.zeros(2), 0.0, False
    for rd, lv in levels(moves(vmax, amax, MOVES, dt)):
        fast = np.maximum(fast, lv.max(axis=0))
        k_end = int(np.nonzero(np.abs(rd) > thr)[0].max(initial=-1))
        if k_end >= 0:
            above = lv[k_end:, 1] > slow[1]  # the correction's rate: the error's bound does not move
            settle = max(settle, dt * int(np.nonzero(above)[0].max(initial=0)))
            unsettled |= bool(above[-1])
    return {"slow": slow, "fast": fast, "settle_s": settle, "unsettled": unsettled}


def quiet_levels(cfg: Config, artifact, configuration: str) -> dict:
    """Per axis: the guard's error and correction-rate levels (rad, rad/s), worst over the config's
    plant and the set's stable vertices, on `guard.motion` level and pitched to the widest of
    `uncertainty.operating_pitch_deg` either way; on the reference generator's moves (`move_levels`);
    and how many vertices were unstable."""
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
        out["axes"][axis] = {"error": err, "rate": rate, "moves": move_levels(cfg, c, plants), "vertices": len(verts),
                             "unstable_vertices": len(verts) + 1 - len(plants)}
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
    ax = [q["axes"][a] for a in AXES]

    def bound(j: int, moved: str) -> tuple:
        caps = cap.error if j == 0 else cap.rate
        return tuple(min(m * (x["error" if j == 0 else "rate"] + x["moves"][moved][j]), c) for x, c in zip(ax, caps))

    e, r, mr = bound(0, "slow"), bound(1, "slow"), bound(1, "fast")
    skipped = sum(x["unstable_vertices"] for x in ax)
    capped = sum(x == c for x, c in zip(e + r, cap.error + cap.rate))
    unsettled = [a for a, x in zip(AXES, ax) if x["moves"]["unsettled"]]
    at_cap = [a for a, x, c in zip(AXES, mr, cap.rate) if x == c]
    note = (f"; {skipped} unstable vertices left out" if skipped else "") + \
        (f"; {capped} of 6 capped at guard.oscillation_deg / rate_dps" if capped else "") + \
        (f"; the moving rate at most guard.rate_dps on {', '.join(at_cap)}" if at_cap else "") + \
        (f"; the moves ring past {TAIL_S:g} s on {', '.join(unsettled)}" if unsettled else "")
    cmd = cfg["commands"]
    return GuardBounds(e, r, f"design: {m:g} × the worst on {q['motion']} and the moves over the set (held: up to "
                       f"{g['move_dps']:g} °/s; moving: {cmd['max_rate_dps']:g} °/s, {cmd['max_accel_dps2']:g} °/s²){note}",
                       mr, tuple(x["moves"]["settle_s"] for x in ax))


_CACHE: dict[str, GuardBounds] = {}


def guard_bounds(cfg: Config, artifact, configuration: str) -> GuardBounds:
    """The bounds the guard watches `configuration` (a double loop) with; computed once per config,
    artifact and configuration in a process (a campaign runs thousands of guarded rigs)."""
    key = json.dumps([cfg.raw, cfg.source, artifact.fingerprint, artifact.meta.get("kind"), configuration],
                     sort_keys=True, default=str)  # the fingerprint names the design (its config and gain)
    if key not in _CACHE:
        _CACHE[key] = _bounds(cfg, artifact, configuration)
    return _CACHE[key]

