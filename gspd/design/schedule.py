"""The inner loop's gain schedule on pitch, verified frozen on a grid of pitches and its midpoints.

Pitch enters the design model in one place: the gimbal's kinematic Jacobian J(θ) between the servo
angles and the AHRS's Euler angles (`gspd.model.coupling`). Seed 002 schedules point designs on Mach
number and interpolates their gains linearly; here the point designs' only difference is known in
closed form, so the schedule is that closed form: with `controller.decouple` the daemon applies
J(θ, β)⁻¹ each tick at the pitch servo's angle θ and the estimated base pitch β
(`gspd.control.decoupler`), and the frozen loop at every pitch is the level one (with equal servos,
exactly; where the yaw and roll servos differ, J·G·J⁻¹ is upper triangular, with G_yaw and G_roll
on its diagonal: stable wherever the level loop is, the difference sin θ·(G_roll − G_yaw) a coupling
from roll into yaw). Interpolated point designs would approximate this law between grid points;
the closed form keeps the interpolated loop the verified one at every pitch.

What is checked, at each grid pitch and each midpoint (frozen-parameter stability, the standard
necessary check of a gain schedule):
- the coupled three-axis inner loop as deployed (discrete, ZOH plant, the true Jacobian at θ, the
  controller's map at θ), on the config's servos and on the two mismatch vertices of
  `uncertainty.servo_freq_scale` (yaw slowest and roll fastest, and the reverse), where the axes
  couple; the disturbance channel's H∞ norm on the config's servos;
- the whole double loop of the roll axis (`gspd.design.wholeloop`) at the gain the coupling leaves
  it (1 with the decoupler, cos θ₀ / cos θ without, θ₀ = model.operating_pitch_deg), on the
  uncertainty set's vertices.
A point fails when a case stable at level is unstable there. Without the decoupler, the fixed
design's loop gain on roll grows as 1/cos θ: this check is where that shows.
"""

from __future__ import annotations

import math
from dataclasses import replace

import control
import numpy as np

from ..config import Config, with_values
from ..model import coupling, inner_plant
from .verify import verify_closed_loop

LAW = "J(theta, beta)^-1, gspd.control.decoupler (closed form, every tick)"


def grid(cfg: Config) -> list[tuple[float, bool]]:
    """(pitch in degrees, is-midpoint) over ±design.schedule_pitch_deg, every schedule_step_deg."""
    d = cfg["design"]
    r, step = d["schedule_pitch_deg"], d["schedule_step_deg"]
    n = max(1, int(math.ceil(r / step - 1e-9)))
    points = list(np.linspace(-r, r, 2 * n + 1)) if r > 0 else [0.0]
    out = []
    for i, p in enumerate(points):
        out.append((float(p), False))
        if i + 1 < len(points):
            out.append((float(0.5 * (p + points[i + 1])), True))
    return out


def controller_map(cfg: Config, pitch: float) -> np.ndarray:
    """The map the daemon applies after K at the pitch servo angle `pitch` (rad), level base."""
    if cfg["controller"]["decouple"]:
        return np.linalg.inv(coupling(pitch))
    return np.eye(3)  # the fixed design's J(θ₀)⁻¹ is inside K already (gspd.design.rig.assemble)


def roll_gain(cfg: Config, pitch: float) -> float:
    """The roll axis's loop gain the coupling leaves at `pitch` (rad), relative to the design's."""
    if cfg["controller"]["decouple"]:
        return 1.0
    return math.cos(math.radians(cfg["model"]["operating_pitch_deg"])) / math.cos(pitch)


def _scaled(cfg: Config, yaw: float, roll: float) -> Config:
    f = {a: cfg["servos"][a]["natural_freq_hz"] for a in ("yaw", "roll")}
    return with_values(cfg, {"servos.yaw.natural_freq_hz": f["yaw"] * yaw, "servos.roll.natural_freq_hz": f["roll"] * roll})


def mismatch_cases(cfg: Config) -> dict[str, Config]:
    """The config's servos, and the yaw/roll mismatch vertices of the uncertainty set."""
    lo, hi = cfg["uncertainty"]["servo_freq_scale"]
    return {"nominal": cfg, "yaw slow, roll fast": _scaled(cfg, lo, hi), "yaw fast, roll slow": _scaled(cfg, hi, lo)}


def frozen_inner(cfg: Config, K: control.StateSpace, pitch: float, hinf: bool = False):
    """The coupled inner loop frozen at `pitch` (rad): the plant through the true Jacobian there."""
    ip = inner_plant(cfg, jacobian=coupling(pitch))
    M = controller_map(cfg, pitch)
    Kp = control.ss(K.A, K.B, M @ np.asarray(K.C), M @ np.asarray(K.D), K.dt)
    P = control.c2d(ip.P, K.dt, "zoh")
    kw = {"z_inf": ip.z_inf, "w_inf": ip.w_inf} if hinf else {}
    return verify_closed_loop(P, Kp, ip.nmeas, ip.ncon, **kw)


def check(cfg: Config, K: control.StateSpace) -> dict:
    """Frozen-parameter checks over the grid; "stable" is false when any point fails."""
    from . import wholeloop as wl

    cases = mismatch_cases(cfg)
    roll = wl.controllers(cfg, K, id_weights=cfg["mpc"]["id_weights"])[2]
    verts = [replace(p, gain=1.0) for p in wl.vertex_plants(cfg, "roll")]
    points, level = [], None
    order = sorted(grid(cfg), key=lambda pm: abs(pm[0]))  # level first: the reference every point is held to
    for pitch_deg, mid in order:
        th = math.radians(pitch_deg)
        inner = {name: frozen_inner(c, K, th, hinf=name == "nominal") for name, c in cases.items()}
        g = roll_gain(cfg, th)
        whole = [wl.spectral_radius(roll, replace(p, gain=g)) for p in verts]
        row = {"pitch_deg": pitch_deg, "midpoint": mid,
               "inner_max_abs_pole": {n: float(v.abscissa) for n, v in inner.items()},
               "inner_stable": {n: bool(v.stable) for n, v in inner.items()},
               "disturbance_hinf": float(inner["nominal"].hinf),
               "roll_gain": g, "whole_roll_worst_radius": float(max(whole)),
               "whole_roll_stable": [bool(r < 1 - 1e-9) for r in whole]}
        if level is None:
            level = row
        bad = [n for n in cases if level["inner_stable"][n] and not row["inner_stable"][n]]
        bad += [f"whole loop, roll vertex {i}" for i, (a, b) in enumerate(zip(level["whole_roll_stable"], row["whole_roll_stable"])) if a and not b]
        row["fails"] = bad
        points.append(row)
    points.sort(key=lambda r: r["pitch_deg"])
    failed = [r for r in points if r["fails"]]
    d = cfg["design"]
    return {"law": LAW if cfg["controller"]["decouple"] else "fixed (no decoupler): K designed at model.operating_pitch_deg",
            "range_deg": d["schedule_pitch_deg"], "step_deg": d["schedule_step_deg"], "points": points,
            "stable": not failed, "failed_deg": [r["pitch_deg"] for r in failed],
            "level_disturbance_hinf": level["disturbance_hinf"],
            "worst_disturbance_hinf": max(r["disturbance_hinf"] for r in points)}


def describe(s: dict) -> str:
    n, bad = len(s["points"]), len(s["failed_deg"])
    head = (f"pitch schedule ({s['law']}): frozen loops checked at {n} pitches over ±{s['range_deg']:g}° "
            f"(grid {s['step_deg']:g}° and midpoints): {n - bad}/{n} hold")
    if bad:
        first = min(s["failed_deg"], key=abs)
        row = next(r for r in s["points"] if r["pitch_deg"] == first)
        return head + f"; first fails at {first:+.1f}° ({', '.join(row['fails'])})"
    return head + f"; disturbance H-inf {s['worst_disturbance_hinf']:.4g} at worst, {s['level_disturbance_hinf']:.4g} level"


def holds_to(s: dict) -> float:
    """The widest |pitch| (degrees) up to which every checked point holds."""
    bad = [abs(p) for p in s["failed_deg"]]
    if not bad:
        return s["range_deg"]
    return max([abs(r["pitch_deg"]) for r in s["points"] if abs(r["pitch_deg"]) < min(bad)], default=0.0)


def refusal(s: dict) -> str:
    """The design's one-line refusal: where it fails, how far it holds, which keys to change."""
    first = min(s["failed_deg"], key=abs)
    row = next(r for r in s["points"] if r["pitch_deg"] == first)
    return (f"the frozen loop is unstable at pitch {first:+.1f}° ({', '.join(row['fails'][:3])}"
            f"{', …' if len(row['fails']) > 3 else ''}): it holds to ±{holds_to(s):g}° of the "
            f"±{s['range_deg']:g}° asked; set design.schedule_pitch_deg ≤ {holds_to(s):g}"
            + (" or controller.decouple = true" if not s["law"].startswith("J(") else ""))
