"""Whether the loop may model a sway the running daemon has measured (`estimator.sway_adopt`): the
same whole-loop check `gspd design` makes (stable at the nominal plant, on every vertex of
`[uncertainty]` and on its sampled rigs), with the sway's resonator at the measured frequencies,
and on the axes that get one the disturbance H∞ at the vertices with 3 ms more delay within
`gspd tune`'s bound (`MAX_HINF`): a loop stable everywhere that passes more base motion than that
swung the set's slow, late corners on the lockstep rig (docs/control.md § "Three more levers").

numpy/scipy only. The daemon runs it in a worker process (`worker`, below), never in its own:
seconds of numpy there would hold the GIL against the ticks."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..config import AXES, Config
from . import wholeloop as wl
from .tune import MAX_HINF, set_plants, with_values


@dataclass(frozen=True)
class SwayVerdict:
    ok: bool
    cfg: Config  # the config with the sway frequencies set
    reason: str  # what failed, or the figures of what held
    hinf: float  # the worst disturbance H∞ at the vertices + margin on the axes given a sway (nan: none)


def sway_values(freqs: tuple[float, float, float]) -> dict[str, float]:
    """The config keys that model `freqs` (Hz per axis, 0: none)."""
    return {f"estimator.sway_{a}_hz": round(float(f), 3) for a, f in zip(AXES, freqs)}


def verify_sway(cfg: Config, artifact, freqs: tuple[float, float, float], *, margin_s: float = 0.003,
                max_hinf: float = MAX_HINF) -> SwayVerdict:
    """`cfg` with the sway modelled at `freqs`, judged as `gspd design` and `gspd tune` judge a loop."""
    new = with_values(cfg, sway_values(freqs))
    v = new["verify"]
    chk = wl.check(new, artifact, samples=v["samples"], seed=v["seed"])
    for axis, a in chk["axes"].items():
        if not a["nominal"]["stable"]:
            return SwayVerdict(False, new, f"{axis}: the whole loop is unstable on the config's own plant", math.nan)
        if a["vertices_stable"] < a["vertices"] or a["sampled_stable"] < chk["samples"]:
            return SwayVerdict(False, new, f"{axis}: unstable on {a['vertices'] - a['vertices_stable']} of {a['vertices']} "
                               f"vertices and {chk['samples'] - a['sampled_stable']} of {chk['samples']} sampled rigs of "
                               "[uncertainty]", math.nan)
    cs = wl.controllers(new, artifact, id_weights=new["mpc"]["id_weights"])
    hinf = math.nan
    for i, (axis, f) in enumerate(zip(AXES, freqs)):
        if f <= 0:
            continue
        ps = set_plants(new, axis, margin_s)
        h = max(wl.disturbance_hinf(cs[i], p) for p in ps[len(ps) // 2:])  # the vertices with the margin's delay
        hinf = h if math.isnan(hinf) else max(hinf, h)
        if h > max_hinf:
            return SwayVerdict(False, new, f"{axis}: passes {h:.3g}× the base's motion at a vertex with {1e3 * margin_s:g} ms "
                               f"more delay (at most {max_hinf:g}, gspd tune's bound)", h)
    worst = max(chk["axes"].values(), key=lambda a: a["worst_vertex"]["disturbance_hinf"] or 0.0)["worst_vertex"]
    return SwayVerdict(True, new, f"whole loop stable at the nominal plant, on every vertex and {chk['samples']} sampled rigs; "
                       f"disturbance H-inf {worst['disturbance_hinf']:.3g} at the worst vertex, "
                       f"{hinf:.3g} with {1e3 * margin_s:g} ms more delay", hinf)


def check_and_bound(cfg: Config, artifact, freqs: tuple[float, float, float], configurations: list[str]):
    """The daemon's worker process (picklable in and out): the verdict, and where it holds the guard's
    bounds for each double-loop configuration (the whole loop's worst level over the set)."""
    from .guardbounds import guard_bounds

    v = verify_sway(cfg, artifact, freqs)
    return v, ({n: guard_bounds(v.cfg, artifact, n) for n in configurations} if v.ok else {})


def worker() -> None:
    """`python -m gspd.design.swaycheck`: the daemon's worker process, at a low CPU priority (nice 10:
    the daemon's ticks come first; at 19, on a 2-CPU machine busy with the virtual rig and a
    subscriber, the 6 s check took 25 s to over a minute) and in a session of its own (a terminal's Ctrl-C is the daemon's to
    handle). Reads a pickled (cfg, artifact, freqs, configurations) on stdin and writes a pickled
    ("ok", (verdict, bounds)) or ("error", message) on stdout."""
    import os
    import pickle
    import sys

    try:
        os.nice(10)
    except OSError:
        pass
    try:
        reply = ("ok", check_and_bound(*pickle.load(sys.stdin.buffer)))
    except Exception as exc:  # the daemon says it in the refusal's reason
        reply = ("error", f"{type(exc).__name__}: {exc}")
    pickle.dump(reply, sys.stdout.buffer)
    sys.stdout.flush()


if __name__ == "__main__":  # run as the real module, so that what it pickles names gspd.design.swaycheck
    from gspd.design.swaycheck import worker as _worker

    _worker()
