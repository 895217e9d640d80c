"""The rig's inner-loop design: per-axis LMI syntheses, assembled, discretized and verified.

Each axis is designed on its own 6-state generalized plant (`gspd.model.inner_plant(cfg, (axis,))`):
with the linear servo model the same on every axis, J·G(s)·I = G(s)·J, so a static decoupler
u = J⁻¹·v makes the coupled plant three independent ones; where the servos differ that is an
approximation, and the coupled 18-state closed loop is verified as it is. Identical axis problems
are solved once. The controller is discretized (Tustin) at the loop rate and verified again in
discrete time against the ZOH plant, and under servo-bandwidth and delay perturbations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import control
import numpy as np

from ..config import AXES, Config, design_value
from ..model import design_coupling, inner_plant
from .lmi import Design, Disk, SynthesisError, hinf_lmi, mixed_h2hinf, h2_lmi
from .verify import Verification, verify_closed_loop

ROBUSTNESS_GRID = [(bw, dl) for bw in (0.7, 1.0, 1.3) for dl in (0.5, 1.0, 1.5)]  # ±30 % bandwidth, ±50 % delay


def subplant(P: control.StateSpace, z, w, nmeas: int, ncon: int) -> control.StateSpace:
    """P restricted to one performance channel: (w, u) → (z, y)."""
    cols = list(w) + list(range(P.ninputs - ncon, P.ninputs))
    rows = list(z) + list(range(P.noutputs - nmeas, P.noutputs))
    return control.ss(P.A, np.asarray(P.B)[:, cols], np.asarray(P.C)[rows], np.asarray(P.D)[np.ix_(rows, cols)])


@dataclass
class AxisDesign:
    axis: str
    design: Design
    gamma_opt: float | None  # pure H∞ optimum of the axis (mixed designs)


@dataclass
class RigDesign:
    K_continuous: control.StateSpace
    K: control.StateSpace  # discrete, at the loop period
    axes: list[AxisDesign]
    continuous: Verification
    discrete: Verification
    robustness: list[dict] = field(default_factory=list)
    schedule: dict | None = None  # the pitch schedule's frozen checks (gspd.design.schedule)

    def summary(self) -> dict:
        def ver(v: Verification) -> dict:
            return {"stable": v.stable, "abscissa": v.abscissa, "hinf": v.hinf, "h2": v.h2}
        return {
            "axes": {a.axis: {**a.design.summary(), "gamma_opt": a.gamma_opt} for a in self.axes},
            "closed_loop_continuous": ver(self.continuous),
            "closed_loop_discrete": ver(self.discrete),
            "robustness": self.robustness,
            "schedule": self.schedule,
        }


def design_axis(cfg: Config, axis: str) -> AxisDesign:
    d = cfg["design"]
    ip = inner_plant(cfg, (axis,))
    region = [Disk(2 * math.pi * d["pole_radius_hz"])]
    flat = inner_plant(cfg, (axis,), rolloff=False)  # the H∞ channel does not see the effort roll-off
    hinf_part = subplant(flat.P, flat.z_inf, flat.w_inf, flat.nmeas, flat.ncon)
    if d["kind"] == "hinf":
        return AxisDesign(axis, hinf_lmi(hinf_part, ip.nmeas, ip.ncon, region=region, backoff=d["backoff"], design=True), None)
    if d["kind"] == "h2":
        sub = subplant(ip.P, ip.z_2, ip.w_2, ip.nmeas, ip.ncon)
        return AxisDesign(axis, h2_lmi(sub, ip.nmeas, ip.ncon, region=region, backoff=d["backoff"], design=True), None)
    gamma, gamma_opt = d["gamma"], None
    if gamma == 0:
        sub = hinf_part
        gamma_opt = hinf_lmi(sub, ip.nmeas, ip.ncon, region=region, backoff=d["backoff"], design=True).gamma_bound
        gamma = d["gamma_factor"] * gamma_opt
    m = mixed_h2hinf(ip.P, ip.nmeas, ip.ncon, z_inf=ip.z_inf, w_inf=ip.w_inf, z_2=ip.z_2, w_2=ip.w_2,
                     gamma=gamma, region=region, backoff=d["backoff"])
    return AxisDesign(axis, m, gamma_opt)


def _axis_key(cfg: Config, axis: str) -> bytes:
    P = inner_plant(cfg, (axis,)).P
    return b"".join(np.asarray(M, dtype=float).tobytes() for M in (P.A, P.B, P.C, P.D))


def assemble(cfg: Config, Ks: list[control.StateSpace]) -> control.StateSpace:
    """Block-diagonal per-axis controllers on the full y = [e(3), ė(3), ξ(3)], then u = J⁻¹·v."""
    blk = control.append(*Ks)
    k = len(AXES)
    perm = np.zeros((3 * k, 3 * k))  # block input j*3+m  <- full y index m*k + j
    for j in range(k):
        for m in range(3):
            perm[3 * j + m, m * k + j] = 1.0
    Jinv = np.linalg.inv(design_coupling(cfg))
    return control.ss(blk.A, np.asarray(blk.B) @ perm, Jinv @ np.asarray(blk.C), Jinv @ np.asarray(blk.D) @ perm, blk.dt)


def verify_rig(cfg: Config, K: control.StateSpace, **scales) -> Verification:
    ip = inner_plant(cfg, **scales)
    P = ip.P if not K.dt else control.c2d(ip.P, K.dt, "zoh")
    return verify_closed_loop(P, K, ip.nmeas, ip.ncon, z_inf=ip.z_inf, w_inf=ip.w_inf, z_2=ip.z_2, w_2=ip.w_2)


def design_rig(cfg: Config, progress: Callable[[str], None] = lambda s: None) -> RigDesign:
    cache: dict[bytes, AxisDesign] = {}
    axes = []
    for axis in AXES:
        key = _axis_key(cfg, axis)
        if key not in cache:
            progress(f"designing {axis} axis ({cfg['design']['kind']})")
            cache[key] = design_axis(cfg, axis)
        else:
            progress(f"{axis} axis: same design problem as an earlier axis, reusing its controller")
        ad = cache[key]
        axes.append(AxisDesign(axis, ad.design, ad.gamma_opt))
    Kc = assemble(cfg, [a.design.K for a in axes])
    g = design_value(cfg, "inner_gain")  # the whole-loop tuning's gain (gspd.design.tune); verified as it is deployed
    Kc = control.ss(Kc.A, Kc.B, g * np.asarray(Kc.C), g * np.asarray(Kc.D))
    vc = verify_rig(cfg, Kc)
    if not vc.stable:
        raise SynthesisError(f"coupled continuous closed loop is unstable (abscissa {vc.abscissa:.4g}): "
                             "the per-axis designs do not hold at this operating pitch")
    dt = 1.0 / cfg["loop"]["rate_hz"]
    Kd = control.sample_system(Kc, dt, "tustin")
    vd = verify_rig(cfg, Kd)
    if not vd.stable:
        raise SynthesisError(f"discrete closed loop at {cfg['loop']['rate_hz']} Hz is unstable (max |z| {vd.abscissa:.4g})")
    progress("checking robustness: servo bandwidth ±30 %, delay ±50 %")
    robust = []
    for bw, dl in ROBUSTNESS_GRID:
        v = verify_rig(cfg, Kd, bandwidth_scale=bw, delay_scale=dl)
        robust.append({"bandwidth_scale": bw, "delay_scale": dl, "stable": v.stable, "max_abs_pole": v.abscissa})
    from . import schedule

    progress(f"checking the pitch schedule: frozen loops over ±{cfg['design']['schedule_pitch_deg']:g}°")
    sched = schedule.check(cfg, Kd)
    if not sched["stable"]:
        raise SynthesisError(schedule.refusal(sched))
    return RigDesign(Kc, Kd, axes, vc, vd, robust, sched)
