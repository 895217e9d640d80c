"""Tuning of the double loop over the uncertainty set, on the whole-loop model.

The knobs that set how hard the loop pushes — the estimator's bandwidth and its trust in the gyro,
the MPC's weights and the inner loop's gain — are chosen to beat the tuned PID on the training
scenario, subject to the loop being stable on every vertex of `[uncertainty]` and on the same
vertices with `margin_s` of extra delay. The default objective (`pid-ratio`) runs the training
scenario's whole base motion (sway, vibration, bumps), with the AHRS's noise and its sampling
(`wholeloop.sensed_response`), on the nominal plant and every vertex, per axis, and scores the
double loop's error as a ratio to the PID's on the same plant: per axis the mean of the worst ratio
and the mean ratio, then the mean over the axes. The older objectives (`worst`, `nominal`,
`balanced`) judge one axis's error on the scenario's sway and bumps alone, without vibration or
noise: the knobs they found (estimator 0.002, inner gain 0.362) track 0.98× the PID at the median
of 200 rigs, the `pid-ratio` ones 0.78× and ≤ 1.0× on all 200 (with the per-axis anti-windup;
docs/control.md § Over the uncertainty set). This is
multi-model tuning in the sense of MATLAB's `systune` with several plants: the nominal plant is
one member of the set, not the design point. The search is Nelder–Mead in log space
(scipy.optimize), each candidate judged by `gspd.design.wholeloop`; an unstable candidate scores
200 + its excess spectral radius, and a stable one that passes more of the base's motion than
`max_hinf` at a vertex 100 + the log of the excess, so the search walks back into the set's bounds.
The result is a config fragment, to be judged in closed loop with `gspd bench robust`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from .. import config
from ..config import AXES, Config
from . import wholeloop as wl

# (section, key, lower, upper): what the search may move, and how far (log-space bounds).
KNOBS = (
    # the base's acceleration density: the estimate's bandwidth. Slow as it is, the estimate follows a
    # fast base through the gyro (a 45° base step in 0.15 s, or 30° in 0.1 s: no sample rejected at 1e-4)
    ("estimator", "disturbance_accel", 1e-4, 10.0),
    ("estimator", "gyro_noise", 1e-5, 1e-2),  # how far the estimate trusts the gyro against the angle
    ("mpc", "q_error", 1.0, 1e5),
    ("mpc", "q_integral", 0.01, 1e4),
    ("mpc", "r_rate", 0.01, 1e4),
    ("design", "inner_gain", 0.05, 2.0),
)
# The knobs before the tuning, from which the config's defaults were tuned (`gspd tune` from these
# gives them back): a double loop unstable on most of the set, which the tests use as the loop the
# run-time guard must catch.
BEFORE = {"estimator": {"disturbance_accel": 0.1, "gyro_noise": 5.2e-4},
          "mpc": {"q_error": 100.0, "q_integral": 10.0, "r_rate": 10.0}, "design": {"inner_gain": 1.0}}

# log10 steps from the start point, looked at first, along the two knobs that trade robustness most
START_GRID = [{"estimator.disturbance_accel": dq, "design.inner_gain": dg} for dq in (-1.0, -1.5, -2.0) for dg in (0.0, -0.3, -0.6)]
# the spectral radius per tick the search accepts, over the modes that move the servo
# (`wholeloop.radius_seen`: the defaults' slowest is 0.9986; the inner integral the servo never
# sees sits at 0.99997 in the mixed loop and at 1 − 5e-8 in the H∞ one)
STABLE_BELOW = 1.0 - 1e-5
# The most base motion the tuned loop may pass at a vertex of the set with the margin's extra delay:
# the whole loop's disturbance H∞ (base attitude → error, `wholeloop.disturbance_hinf`). Stable is
# not enough there. On the lockstep rig's corners (`gspd bench robust --corners`), knobs at 12.2 (the
# defaults) held all 32; at 15 the mixed rows held them and ID-MPC/H∞ reached 15°; at 20, 44 and
# 4300 ID-MPC/H2-H∞ was unstable on 4, 4 and 6 of them, every vertex stable on the model
# (docs/control.md § "Three more levers").
MAX_HINF = 15.0
# the objective's values: a candidate unstable somewhere scores from UNSTABLE up, one that passes
# more than `max_hinf` from OUTSIDE up (so the search walks back into the set's bounds)
OUTSIDE, UNSTABLE = 100.0, 200.0


def format_figure(objective: str, v: float) -> str:
    """A worst or nominal figure (or the objective's value) in its unit."""
    if not math.isfinite(v):  # a worst case: the candidate was outside the bounds
        return "unstable, or passing more base motion than the bound, somewhere"
    if v >= UNSTABLE:
        return "unstable somewhere"
    if v >= OUTSIDE:
        return "more base motion through than the bound somewhere"
    return f"{v:.3f}× the PID" if objective == "pid-ratio" else f"{math.degrees(v):.3f}° RMS"


@dataclass
class TuneResult:
    start: dict  # knob "section.key" -> value
    tuned: dict
    start_worst: float  # the worst case over the set (inf: unstable somewhere): rad RMS, or × the PID's (pid-ratio)
    tuned_worst: float
    tuned_nominal: float  # the nominal plant's, in the same unit
    evaluations: int
    sway: list  # (frequency Hz, amplitude rad) of the training scenario's base sinusoids
    objective: str = "pid-ratio"

    def format(self, v: float) -> str:
        return format_figure(self.objective, v)

    def fragment(self) -> str:
        """The tuned knobs as a TOML fragment for `--config`."""
        what = {"worst": "min–max over [uncertainty]", "nominal": "best on the nominal plant, stable on [uncertainty]",
                "balanced": "best mean of the worst vertex and the nominal plant, stable on [uncertainty]",
                "pid-ratio": "best against the tuned PID over [uncertainty] (mean of the worst and the mean ratio), stable on it"}[self.objective]
        figure = "worst ratio to the PID" if self.objective == "pid-ratio" else "worst-case disturbance error"
        lines = [f"# gspd tune: the double loop's knobs, {what} on the whole-loop model",
                 f"# {figure} {self.format(self.tuned_worst)} (was {self.format(self.start_worst)}); "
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


def sway_of(scenario, required: bool = True) -> list[tuple[float, float]]:
    """The training scenario's base sinusoids as (frequency Hz, amplitude rad); none is an error when
    `required` (the sway objectives have nothing else to reject)."""
    out = [(s["frequency_hz"], math.radians(s["amplitude_deg"])) for s in scenario["base"]["sinusoid"]]
    if required and not out:
        raise ValueError("the training scenario has no [[base.sinusoid]]: nothing to reject")
    return out


def bumps_of(scenario) -> list[tuple[float, float]]:
    """The training scenario's base steps as (amplitude rad, rise s)."""
    return [(math.radians(s["amplitude_deg"]), s["rise_s"]) for s in scenario["base"]["step"]]


def with_values(cfg: Config, values: dict) -> Config:
    """`cfg` with the knobs of `values` ("section.key" → number) set, as floats."""
    return config.with_values(cfg, {k: float(v) for k, v in values.items()})


# the ratio to the PID over the set on the whole training motion; or, on its sway and bumps alone, the
# worst vertex's error, the nominal plant's, or their mean (all: stable on the set)
OBJECTIVES = ("pid-ratio", "worst", "nominal", "balanced")


class _Ratio:
    """The `pid-ratio` objective's data: per axis with motion, the training motion, the plants (the
    nominal first, then the vertices) and the PID's error on each."""

    def __init__(self, cfg: Config, scenario, skip_s: float = 1.0):
        self.dt = 1.0 / cfg["loop"]["rate_hz"]
        base, ref = wl.scenario_motion(scenario, self.dt)
        if not np.any(base):
            raise ValueError("the training scenario has no base motion ([[base.sinusoid]], [[base.noise]] or "
                             "[[base.step]]): nothing to reject")
        self.skip = int(round(skip_s / self.dt))  # the start (the estimator settling) does not count
        self.sensing = wl.Sensing.of(cfg, scenario["ahrs"])
        self.draws = np.random.default_rng(0).standard_normal((2, len(base)))
        pid = wl.pid_controller(cfg)
        self.axes = []
        for i, axis in enumerate(AXES):
            w, r = base[:, i] - ref[:, i], ref[:, i]
            plants = [wl.nominal_plant(cfg, axis)] + wl.vertex_plants(cfg, axis)
            if np.any(base[:, i]) or self.sensing.angle or self.sensing.gyro:  # else the axis has nothing to reject
                self.axes.append((i, w, r, plants, [self.error(pid, p, w, r) for p in plants]))

    def error(self, c, p, w, r) -> float:
        e = wl.sensed_response(c, p, w, r, self.sensing, self.draws)[0][self.skip:]
        return math.sqrt(float(e @ e) / len(e))

    def ratios(self, cs) -> list[list[float]]:
        """Per axis, the double loop's error ÷ the PID's on each plant (nominal first)."""
        return [[self.error(cs[i], p, w, r) / q for p, q in zip(plants, pid)] for i, w, r, plants, pid in self.axes]

    @staticmethod
    def score(ratios: list[list[float]]) -> float:
        return float(np.mean([0.5 * (max(x) + float(np.mean(x))) for x in ratios]))


def tune(cfg: Config, K, scenario, *, axis: str = "pitch", budget: int = 250, margin_s: float = 0.003,
         max_hinf: float = MAX_HINF, objective_of: str = "pid-ratio",
         progress: Callable[[int, float], None] = lambda k, best: None) -> TuneResult:
    """Tune KNOBS against the set's vertices: `pid-ratio` on every axis the training scenario moves,
    the others on `axis` (the axes share servos by default); stable on every vertex with and without
    `margin_s` more delay, and passing at most `max_hinf` of the base's motion with it. `K` is the
    synthesized inner loop at design.inner_gain = 1 (design.hinf_inner_gain for the pure H∞ design:
    its gain is one of the knobs)."""
    if objective_of not in OBJECTIVES:
        raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective_of!r}")
    sway = sway_of(scenario, required=objective_of != "pid-ratio")
    ratio = _Ratio(cfg, scenario) if objective_of == "pid-ratio" else None
    checked = [AXES[a[0]] for a in ratio.axes] if ratio else [axis]  # the axes whose stability is judged
    plants = {a: set_plants(cfg, a, margin_s) for a in checked}
    margin_plants = {a: ps[len(ps) // 2:] for a, ps in plants.items()}  # the vertices with the margin's delay
    nominal = wl.nominal_plant(cfg, axis)
    gain = config.design_key(cfg, "inner_gain")  # the pure H∞ design has its own

    def knob(name: str) -> str:
        return gain if name == "design.inner_gain" else name

    names = [knob(f"{s}.{k}") for s, k, _, _ in KNOBS]
    lo = np.log10([b for _, _, b, _ in KNOBS])
    hi = np.log10([b for _, _, _, b in KNOBS])
    start = {n: float(cfg[n.split(".")[0]][n.split(".")[1]]) for n in names}
    ai = AXES.index(axis)

    def controllers(x: np.ndarray) -> list:
        vals = dict(zip(names, 10 ** np.clip(x, lo, hi)))
        g = vals[gain]
        return [replace(c, CK=c.CK * g, DK=c.DK * g) for c in wl.controllers(with_values(cfg, vals), K, id_weights=cfg["mpc"]["id_weights"])]

    bumps = bumps_of(scenario)

    def error(c, p) -> float:
        """The plant's error on the training disturbances: each sway in steady state and each bump's
        2 s after it, root-sum-square (the scenario has them on different axes; here all on one)."""
        return math.sqrt(sum(wl.sinusoid_error(c, p, f, a) ** 2 for f, a in sway)
                         + sum(wl.step_error(c, p, a, r) ** 2 for a, r in bumps))

    def figures(cs) -> tuple[float, float, float]:
        """(objective, worst, nominal) of a stable candidate."""
        if ratio is not None:
            rs = ratio.ratios(cs)
            return ratio.score(rs), max(max(x) for x in rs), float(np.mean([x[0] for x in rs]))
        c = cs[ai]
        worst, nom = max(error(c, p) for p in plants[axis]), error(c, nominal)
        return {"worst": worst, "nominal": nom, "balanced": 0.5 * (worst + nom)}[objective_of], worst, nom

    count = [0]
    best = [math.inf]

    def objective(x: np.ndarray) -> float:
        count[0] += 1
        cs = controllers(x)
        excess = max(wl.radius_seen(cs[AXES.index(a)], p) for a in checked for p in plants[a]) - STABLE_BELOW
        if excess > 0:
            val = UNSTABLE + 100.0 * excess
        else:
            h = max(wl.disturbance_hinf(cs[AXES.index(a)], p) for a in checked for p in margin_plants[a])
            val = OUTSIDE + math.log10(h / max_hinf) if h > max_hinf else figures(cs)[0]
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
        moved = {knob(n): v for n, v in step.items()}
        x = np.clip(x0 + np.array([moved.get(n, 0.0) for n in names]), lo, hi)
        xs.append(x)
        fs.append(objective(x))
    k = int(np.argmin(fs))
    res = minimize(objective, xs[k], method="Nelder-Mead",
                   options={"maxfev": max(1, budget - len(xs)), "xatol": 0.01, "fatol": 1e-5, "adaptive": True})
    x, fx = (res.x, res.fun) if res.fun <= fs[k] else (xs[k], fs[k])
    start_worst = figures(controllers(x0))[1] if f0 < OUTSIDE else math.inf
    _, worst, nom = figures(controllers(x))
    return TuneResult(start=start, tuned={n: float(v) for n, v in zip(names, 10 ** np.clip(x, lo, hi))},
                      start_worst=start_worst, tuned_worst=worst if fx < OUTSIDE else math.inf,
                      tuned_nominal=nom, evaluations=count[0], sway=sway, objective=objective_of)
