"""The H2/H∞ trade-off (seed 003 Fig. 4): mixed designs over a range of γ, the front, and its knee."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..config import Config
from ..model import inner_plant
from .lmi import Disk, SynthesisError, hinf_lmi, mixed_h2hinf
from .rig import subplant


@dataclass
class ParetoPoint:
    gamma_bound: float
    gamma_actual: float
    h2_bound: float
    h2_actual: float


@dataclass
class Front:
    axis: str
    gamma_opt: float
    points: list[ParetoPoint]
    failed: list[tuple[float, str]]
    knee: int

    def to_json(self) -> dict:
        return {"axis": self.axis, "gamma_opt": self.gamma_opt, "knee": self.knee,
                "knee_gamma_factor": self.points[self.knee].gamma_bound / self.gamma_opt if self.points else None,
                "points": [asdict(p) for p in self.points], "failed": [{"gamma": g, "reason": r} for g, r in self.failed]}


def knee_index(gammas: np.ndarray, h2s: np.ndarray) -> int:
    """The point farthest from the chord joining the front's ends, in normalized log coordinates."""
    x, y = np.log(gammas), np.log(h2s)
    x = (x - x.min()) / (np.ptp(x) or 1.0)
    y = (y - y.min()) / (np.ptp(y) or 1.0)
    a, b = np.array([x[0], y[0]]), np.array([x[-1], y[-1]])
    d = b - a
    dist = np.abs(d[0] * (y - a[1]) - d[1] * (x - a[0])) / (np.hypot(*d) or 1.0)
    return int(np.argmax(dist))


def sweep(cfg: Config, axis: str = "pitch", n: int = 20, max_factor: float = 20.0, progress: bool = True) -> Front:
    d = cfg["design"]
    ip = inner_plant(cfg, (axis,))
    region = [Disk(2 * math.pi * d["pole_radius_hz"])]
    flat = inner_plant(cfg, (axis,), rolloff=False)  # the H∞ channel does not see the effort roll-off
    sub = subplant(flat.P, flat.z_inf, flat.w_inf, flat.nmeas, flat.ncon)
    g_opt = hinf_lmi(sub, ip.nmeas, ip.ncon, region=region, backoff=d["backoff"], design=True).gamma_bound
    gammas = g_opt * np.geomspace(1.0 + 2 * d["backoff"], max_factor, n)
    points, failed = [], []
    from tqdm import tqdm

    for g in tqdm(gammas, desc=f"Pareto sweep ({axis})", unit="design", disable=not progress):
        try:
            m = mixed_h2hinf(ip.P, ip.nmeas, ip.ncon, z_inf=ip.z_inf, w_inf=ip.w_inf, z_2=ip.z_2, w_2=ip.w_2,
                             gamma=float(g), region=region, backoff=d["backoff"])
            points.append(ParetoPoint(float(g), m.gamma, m.h2_bound, m.h2))
        except SynthesisError as exc:
            failed.append((float(g), str(exc)))
    if len(points) < 3:
        raise SynthesisError(f"Pareto sweep: only {len(points)} of {n} designs succeeded: " + "; ".join(r for _, r in failed[:3]))
    k = knee_index(np.array([p.gamma_bound for p in points]), np.array([p.h2_bound for p in points]))
    return Front(axis, float(g_opt), points, failed, k)


def save(front: Front, png: Path) -> Path:
    """The front as data (next to the PNG, .json) and as a plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = png.with_suffix(".json")
    data.write_text(json.dumps(front.to_json(), indent=1))
    g_b = [p.gamma_bound for p in front.points]
    h_b = [p.h2_bound for p in front.points]
    g_a = [p.gamma_actual for p in front.points]
    h_a = [p.h2_actual for p in front.points]
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    ax.loglog(g_b, h_b, "o-", label="LMI bounds (common Lyapunov)")
    ax.loglog(g_a, h_a, "s--", label="actual closed loop")
    k = front.knee
    ax.loglog([g_b[k]], [h_b[k]], "r*", ms=14, label=f"knee: γ = {g_b[k]:.3g} ({g_b[k] / front.gamma_opt:.2f}·γ_opt)")
    ax.set_xlabel("H∞ bound γ (disturbance → error, effort)")
    ax.set_ylabel("H2 norm (noise → error, integral, effort)")
    ax.set_title(f"Mixed H2/H∞ trade-off, {front.axis} axis")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return data
