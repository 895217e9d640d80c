"""Tuning of the double loop over the uncertainty set, on the whole-loop model.

The knobs that set how hard the loop pushes — the estimator's bandwidth, the MPC's weights and the
inner loop's gain — are chosen to reject the training scenario's base sway and bumps best, subject
to the loop being stable on every vertex of `[uncertainty]` and on the same vertices with
`margin_s` of extra delay. "Best" is the worst vertex's error (min–max), the nominal plant's, or
(the default) their mean. In closed loop (`gspd bench robust`) the min–max point tracks 1.14× the
tuned PID at the median of 200 rigs, the nominal one 0.90× on 20 but with a 17° excursion on one,
the balanced one 1.06× on 200, all stable. This is multi-model tuning in the sense of MATLAB's
`systune` with several plants: the nominal plant is one member of the set, not the design point.
The search is Nelder–Mead in log space (scipy.optimize), each candidate judged by
`gspd.design.wholeloop` (milliseconds per plant); an unstable candidate scores 100 + its excess
spectral radius, so the search walks back into the stable region. The result is a config fragment,
to be judged in closed loop with `gspd bench robust`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from .. import config
from ..config import Config
from . import wholeloop as wl

# (section, key, lower, upper): what the search may move, and how far (log-space bounds).
KNOBS = (
    ("estimator", "disturbance_accel", 2e-3, 10.0),  # below, the estimate lags the base by more than
    # estimator.max_jump_deg on fast sway and the plausibility gate rejects good samples (not in the linear model)
    ("mpc", "q_error", 1.0, 1e5),
    ("mpc", "q_integral", 0.01, 1e4),
    ("mpc", "r_rate", 0.01, 1e4),
    ("design", "inner_gain", 0.05, 2.0),
)
# The knobs before the tuning, from which the config's defaults were tuned (`gspd tune` from these
# gives them back): a double loop unstable on most of the set, which the tests use as the loop the
# run-time guard must catch.
BEFORE = {"estimator": {"disturbance_accel": 0.1}, "mpc": {"q_error": 100.0, "q_integral": 10.0, "r_rate": 10.0},
          "design": {"inner_gain": 1.0}}

# log10 steps from the start point, looked at first, along the two knobs that trade robustness most
START_GRID = [{"estimator.disturbance_accel": dq, "design.inner_gain": dg} for dq in (-1.0, -1.5, -2.0) for dg in (0.0, -0.3, -0.6)]
STABLE_BELOW = 1.0 - 1e-5  # spectral radius per tick the search accepts (the inner integral mode sits at ≈ 0.99997)


@dataclass
class TuneResult:
    start: dict  # knob "section.key" -> value
    tuned: dict
    start_worst: float  # worst-case disturbance error over the set, rad RMS (inf: unstable somewhere)
    tuned_worst: float
    tuned_nominal: float
    evaluations: int
    sway: list  # (frequency Hz, amplitude rad) the objective rejects
    objective: str = "balanced"

    def fragment(self) -> str:
        """The tuned knobs as a TOML fragment for `--config`."""
        what = {"worst": "min–max over [uncertainty]", "nominal": "best on the nominal plant, stable on [uncertainty]",
                "balanced": "best mean of the worst vertex and the nominal plant, stable on [uncertainty]"}[self.objective]
        lines = [f"# gspd tune: the double loop's knobs, {what} on the whole-loop model",
                 f"# worst-case disturbance error {math.degrees(self.tuned_worst):.3f}° RMS (was "
                 f"{'unstable' if not math.isfinite(self.start_worst) else f'{math.degrees(self.start_worst):.3f}°'}); "
                 "judge it in closed loop with `gspd bench robust`"]
        by_section: dict[str, list[str]] = {}
        for name, v in self.tuned.items():
            sec, key = name.split(".")
            by_section.setdefault(sec, []).append(f"{key} = {v:.4g}")
        for sec, kv in by_section.items():
            lines += ["", f"[{sec}]"] + kv
        return "\n".join(lines) + "\n"


def set_plants(cfg: Config, axis: str = "pitch", margin_s: float = 0.003) -> list:
    """The plants a tuned loop must be stable on: the set's vertices, and the same with `margin_s`
    more delay."""
    verts = wl.vertex_plants(cfg, axis)
    return verts + [replace(p, delay_s=p.delay_s + margin_s) for p in verts]


def sway_of(scenario) -> list[tuple[float, float]]:
    """The training scenario's base sinusoids as (frequency Hz, amplitude rad)."""
    out = [(s["frequency_hz"], math.radians(s["amplitude_deg"])) for s in scenario["base"]["sinusoid"]]
    if not out:
        raise ValueError("the training scenario has no [[base.sinusoid]]: nothing to reject")
    return out


def bumps_of(scenario) -> list[tuple[float, float]]:
    """The training scenario's base steps as (amplitude rad, rise s)."""
    return [(math.radians(s["amplitude_deg"]), s["rise_s"]) for s in scenario["base"]["step"]]


def with_values(cfg: Config, values: dict) -> Config:
    """`cfg` with the knobs of `values` ("section.key" → number) set, as floats."""
    return config.with_values(cfg, {k: float(v) for k, v in values.items()})


# minimize the worst vertex's error, the nominal plant's, or their mean (all: stable on the set)
OBJECTIVES = ("worst", "nominal", "balanced")


def tune(cfg: Config, K, scenario, *, axis: str = "pitch", budget: int = 150, margin_s: float = 0.003,
         objective_of: str = "balanced", progress: Callable[[int, float], None] = lambda k, best: None) -> TuneResult:
    """Tune KNOBS for `axis` (the axes share servos by default) against the set's vertices. `K` is the
    synthesized inner loop at design.inner_gain = 1 (its gain is one of the knobs)."""
    sway = sway_of(scenario)
    plants = set_plants(cfg, axis, margin_s)
    nominal = wl.nominal_plant(cfg, axis)
    names = [f"{s}.{k}" for s, k, _, _ in KNOBS]
    lo = np.log10([b for _, _, b, _ in KNOBS])
    hi = np.log10([b for _, _, _, b in KNOBS])
    start = {n: float(cfg[n.split(".")[0]][n.split(".")[1]]) for n in names}
    ai = ["pitch", "yaw", "roll"].index(axis)

    def controller(x: np.ndarray):
        vals = dict(zip(names, 10 ** np.clip(x, lo, hi)))
        c = wl.controllers(with_values(cfg, vals), K, id_weights=cfg["mpc"]["id_weights"])[ai]
        g = vals["design.inner_gain"]
        return vals, replace(c, CK=c.CK * g, DK=c.DK * g)

    bumps = bumps_of(scenario)

    def error(c, p) -> float:
        """The plant's error on the training disturbances: each sway in steady state and each bump's
        2 s after it, root-sum-square (the scenario has them on different axes; here all on one)."""
        return math.sqrt(sum(wl.sinusoid_error(c, p, f, a) ** 2 for f, a in sway)
                         + sum(wl.step_error(c, p, a, r) ** 2 for a, r in bumps))

    def worst(c) -> float:
        return max(error(c, p) for p in plants)

    count = [0]
    best = [math.inf]

    def objective(x: np.ndarray) -> float:
        count[0] += 1
        _, c = controller(x)
        excess = max(wl.spectral_radius(c, p) for p in plants) - STABLE_BELOW
        if excess > 0:
            val = 100.0 + 100.0 * excess
        elif objective_of == "worst":
            val = worst(c)
        elif objective_of == "nominal":
            val = error(c, nominal)
        else:  # balanced
            val = 0.5 * (worst(c) + error(c, nominal))
        best[0] = min(best[0], val)
        progress(count[0], best[0])
        return val

    from scipy.optimize import minimize

    x0 = np.clip(np.log10([start[n] for n in names]), lo, hi)
    f0 = objective(x0)
    # A coarse look first along the two knobs that trade robustness most (the estimator's bandwidth and
    # the inner gain): the search starts from the best of them, stable if any is.
    xs, fs = [x0], [f0]
    for step in START_GRID[: max(0, budget // 3)]:
        x = np.clip(x0 + np.array([step.get(n, 0.0) for n in names]), lo, hi)
        xs.append(x)
        fs.append(objective(x))
    k = int(np.argmin(fs))
    res = minimize(objective, xs[k], method="Nelder-Mead",
                   options={"maxfev": max(1, budget - len(xs)), "xatol": 0.01, "fatol": 1e-5, "adaptive": True})
    x, fx = (res.x, res.fun) if res.fun <= fs[k] else (xs[k], fs[k])
    vals, c = controller(x)
    return TuneResult(start=start, tuned={n: float(v) for n, v in vals.items()},
                      start_worst=worst(controller(x0)[1]) if f0 < 100 else math.inf,
                      tuned_worst=worst(c) if fx < 100 else math.inf,
                      tuned_nominal=error(c, nominal),
                      evaluations=count[0], sway=sway, objective=objective_of)
