"""A fair baseline: the PID's gains tuned by optimization on a training scenario for the nominal rig.

The comparison in `gspd bench compare` and `gspd bench robust` is only as honest as the PID it is
made against. Here (kp, ki, kd) minimize the PID's tracking RMS on the training scenario (its
trajectory, base motion and noise) with the config's own servos and AHRS latency, on the lockstep rig
(Nelder–Mead in log space, scipy.optimize), under the constraint the double loop's tuning has too:
stable on every vertex of `[uncertainty]` and with 3 ms more delay, per axis (the PID's linear loop,
`gspd.design.wholeloop.pid_tick_maps`). Unconstrained, the nominal optimum (0.50° here, ki ≈ 52/s) is
unstable on 5 of the 8 vertices: not a baseline a lab would run. A candidate unstable on the set
scores 1000 + its excess spectral radius without a run; a run that is not stable
(`gspd.robust.stable`) scores 100° + its RMS.

The NLPID shares the gains, and its shaping weights act on top of them: at a large error its
proportional gain doubles and its derivative gain grows 1.66× (the defaults of [shaping]). So the
gains must also hold the NLPID's loop frozen at those weights' corners on the nominal plant
(`nlpid_corners`): a loop unstable there rings once a bump drives the error up. Without that check,
gains tuned for an identified rig's narrow set (ki 66/s, kd 0.040 s) left the NLPID swinging to
11.8° on rigs 2–5 % off the nominal one. Giving the NLPID gains of its own, held to those corners
on the whole set, was tried and dropped: the search then lowers kp until the shaping's integral
fade (t3 ≈ 0 beyond ≈ 6° of error) strands the error of a 40° pointing move, and the NLPID went
beyond 10° on 23.5 % of 200 rigs (10.5 % on the PID's gains).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from .config import AXES, Config
from .design import wholeloop as wl
from .design.tune import STABLE_BELOW, set_plants, with_values

GAINS = (("kp", 1e-3, 10.0), ("ki", 0.1, 200.0), ("kd", 1e-5, 1.0))
UNSTABLE = 100.0  # a score at or above this (degrees) is a candidate unstable in its run or on the set
ERROR_GRID = np.linspace(-math.pi, math.pi, 4001)  # where the shaping weights' extremes are looked for (rad)


def nlpid_corners(shaping: dict) -> list[tuple[float, float]]:
    """The (t1, t2) the NLPID's proportional and derivative weights take at a small error and at the
    corners of what they reach over any error (`gspd.control.shaping.weights`, the integral weight
    at its full 1)."""
    from .control.shaping import weights

    w = np.array([weights(float(e), float(g * e), shaping)[:2] for e in ERROR_GRID for g in (1.0, -1.0)])
    small = weights(0.0, 0.0, shaping)[:2]
    return [(float(small[0]), float(small[1]))] + [(float(t1), float(t2)) for t1 in (w[:, 0].min(), w[:, 0].max())
                                                 for t2 in (w[:, 1].min(), w[:, 1].max())]


def nlpid_radius(law: wl.PIDController, plant, corners: list[tuple[float, float]]) -> float:
    """The worst spectral radius of the NLPID's loop frozen at `corners` (`nlpid_corners`) on `plant`."""
    return max(wl.pid_spectral_radius(replace(law, kp=law.kp * t1, kd=law.kd * t2), plant) for t1, t2 in corners)


@dataclass
class PIDTune:
    start: dict
    tuned: dict
    start_rms: float  # deg
    tuned_rms: float
    nlpid_rms: float  # the NLPID with the tuned gains
    evaluations: int

    def fragment(self) -> str:
        kv = "\n".join(f"{k} = {v:.4g}" for k, v in self.tuned.items())
        return ("# gspd tune --pid: the PID's gains, tuned on the training scenario for the nominal rig\n"
                f"# tracking RMS {self.start_rms:.3f}° -> {self.tuned_rms:.3f}° (NLPID with them {self.nlpid_rms:.3f}°)\n\n[pid]\n{kv}\n")


def nominal_rig(cfg: Config) -> dict:
    """The config's own rig in the campaign's terms (`gspd.robust.rig_scenario`)."""
    return {"servo_freq_scale": dict.fromkeys(AXES, 1.0), "servo_damping": {a: cfg["servos"][a]["damping"] for a in AXES},
            "slew_scale": dict.fromkeys(AXES, 1.0), "ahrs_latency_s": cfg["ahrs"]["latency_s"], "extra_delay_s": 0.0,
            "noise_scale": 1.0, "operating_pitch_deg": 0.0}


def _with_pid(cfg: Config, gains: dict) -> Config:
    return with_values(cfg, {f"pid.{k}": v for k, v in gains.items()})


def tracking(cfg: Config, scenario, configuration: str, duration: float | None, seed: int) -> float:
    """Tracking RMS (deg) of a baseline on the training scenario; 100° + it when not stable."""
    from .closedloop import metrics, reference_of, run
    from .control.pipeline import Pipeline
    from .robust import rig_scenario, stable

    sc = rig_scenario(cfg, scenario, nominal_rig(cfg))
    ref = reference_of(sc)
    r = run(cfg, sc, Pipeline(cfg, configuration, reference=ref), duration or sc["duration"], seed=seed)
    rms = metrics(r)["tracking_rms"]
    ok = stable(np.degrees(r.attitude - r.reference)[r.t >= 1.0]) and math.isfinite(rms)  # as the campaign judges
    return rms if ok else UNSTABLE + (rms if math.isfinite(rms) else UNSTABLE)


def tune_pid(cfg: Config, scenario, *, budget: int = 60, duration: float | None = None, seed: int = 0,
             progress: Callable[[int, float], None] = lambda k, best: None) -> PIDTune:
    from scipy.optimize import minimize

    names = [n for n, _, _ in GAINS]
    lo = np.log10([b for _, b, _ in GAINS])
    hi = np.log10([b for _, _, b in GAINS])
    start = {n: float(cfg["pid"][n]) for n in names}
    count, best = [0], [math.inf]

    def gains(x: np.ndarray) -> dict:
        return dict(zip(names, 10 ** np.clip(x, lo, hi)))

    plants = [p for a in AXES for p in set_plants(cfg, a)]  # per axis: an identified rig's servos differ
    nominals = [wl.nominal_plant(cfg, a) for a in AXES]
    corners = nlpid_corners(cfg["shaping"])
    law = wl.pid_controller(cfg)

    def objective(x: np.ndarray) -> float:
        count[0] += 1
        g = gains(x)
        pid = replace(law, **g)
        excess = max(max(wl.pid_spectral_radius(pid, p) for p in plants),
                     max(nlpid_radius(pid, p, corners) for p in nominals)) - STABLE_BELOW
        val = 10 * UNSTABLE * (1.0 + excess) if excess > 0 else tracking(_with_pid(cfg, g), scenario, "pid", duration, seed)
        best[0] = min(best[0], val)
        progress(count[0], best[0])
        return val

    x0 = np.clip(np.log10([max(start[n], 10 ** lo[i]) for i, n in enumerate(names)]), lo, hi)
    f0 = objective(x0)
    res = minimize(objective, x0, method="Nelder-Mead", options={"maxfev": max(1, budget - 1), "xatol": 0.01, "fatol": 1e-3})
    x, fx = (res.x, res.fun) if res.fun <= f0 else (x0, f0)
    tuned = {n: float(v) for n, v in gains(x).items()}
    return PIDTune(start, tuned, f0, fx, tracking(_with_pid(cfg, tuned), scenario, "nlpid", duration, seed), count[0])
