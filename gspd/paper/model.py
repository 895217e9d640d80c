"""The paper's gyro platform as the controllers see it: its parameters from a case, the inner loop's
generalized plant, and the five controllers' designs through gspd's own LMI toolchain.

Units: torques enter the designs normalized by `design.torque_scale_mNm` (the LMIs are better
conditioned near 1), angles in rad. The inner controller K maps y = [e, ė, ξ] per output to the
normalized torque; U = torque_scale·(U0 + K y) is eq. (17)'s U0 − Uc with K's sign the design's own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np

from ..design.lmi import Design, Disk, hinf_lmi, mixed_h2hinf
from ..design.rig import subplant
from ..model import GYRO_OUTPUTS, GyroParams, InnerPlant, effort_rolloff, gyro_gsp

MNM = 1e-3  # N·m per mN·m


def params(case: dict, uncertain: bool = False) -> GyroParams:
    """The design plant's parameters, or with `uncertain` the Fig. 9 case's true plant."""
    g, u = case["gyro"], case["uncertainty"]
    s = (lambda k: u[k]) if uncertain else (lambda k: 1.0)
    return GyroParams(J=g["platform_inertia_kgm2"] * s("platform_inertia_scale"), I=g["gimbal_inertia_kgm2"],
                      D=g["precession_damping_Nms"] * s("precession_damping_scale"),
                      K=g["precession_stiffness_Nm"] * s("precession_stiffness_scale"),
                      H=g["rotor_momentum_Nms"] * s("rotor_momentum_scale"))


def pairing(p: GyroParams) -> np.ndarray:
    """The signed input for each output that dominates at low frequency (f integrates the gyro's
    reaction −H q̇; s_x = q(X) + f(Z) is steered by channel Z's torque): U = pairing @ u_out."""
    Pm = np.zeros((3, 3))
    for i, (_, b) in enumerate(GYRO_OUTPUTS):
        Pm[b, i] = -1.0  # f_b ≈ −H/(J K' s)·U_b, a negative gain
    return Pm


def design_gyro(p: GyroParams, leak_hz: float) -> control.StateSpace:
    """gyro_gsp in the coordinates (f, q, q̇, h) per channel, h = ḟ + (H/J)·q the platform's angular
    momentum over J, with h leaking at `leak_hz`.

    No torque U_p changes h (eq. 2 with T_s = H q̇: J·ḣ = T_d): the precession torquer moves the platform
    only by tilting the rotor, so h is an uncontrollable mode at 0 that the LMIs (which need every
    unstable mode stabilizable) refuse. A slow leak makes it a stable disturbance state in the design
    model, as the rig's base motion is (model.disturbance_hz); the simulation keeps the true model.
    """
    G = gyro_gsp(p)
    S1 = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 1, p.H / p.J, 0]], dtype=float)
    S = np.kron(np.eye(3), S1)
    Si = np.linalg.inv(S)
    A = S @ np.asarray(G.A) @ Si
    for c in range(3):
        A[4 * c + 3, 4 * c + 3] -= 2 * math.pi * leak_hz
    return control.ss(A, S @ np.asarray(G.B), np.asarray(G.C) @ Si, np.asarray(G.D))


def inner_plant(case: dict, rolloff: bool = True) -> InnerPlant:
    """The inner loop's generalized plant for one channel of the gyro platform, as
    gspd.model.inner_plant is the rig's per axis: the design is decentralized (output s_i steered by
    the torque of channel b, pairing) and verified on the coupled platform (coupled_loop).

    States: the channel (f, q, q̇, h) of design_gyro, the error integral ξ, the effort roll-off W(s)
    (with `rolloff`). Inputs: w∞ = T_d / disturbance_scale, w2 = normalized AHRS angle and rate noise
    (2), u = U / torque_scale. Outputs: z∞ = [w_e·e, w_u·u], z2 = [q_e·e, q_ξ·ξ, W(s)·u],
    y = [e + σ_e n_e, ė + σ_ω n_ω, ξ], e = f against a zero trajectory (the other channel's q in the
    measured s_i = q_a + f_b is the coupling the verification sees).
    """
    d, r = case["design"], case["run"]
    G = design_gyro(params(case), d["disturbance_leak_hz"])
    A4, B4 = np.asarray(G.A)[:4, :4], np.asarray(G.B)[:4]
    us, ds = d["torque_scale_mNm"] * MNM, d["disturbance_scale_mNm"] * MNM
    Bu, Bd = B4[:, 0] * us, B4[:, 3] * ds
    pp = params(case)
    Cs, Cr = np.array([1.0, 0, 0, 0]), np.array([0, -pp.H / pp.J, 0, 1.0])  # f, ḟ = h − (H/J) q
    W = effort_rolloff(1, d["r_effort"], d["rolloff_hz"], d["rolloff_gain"]) if rolloff else None
    nw = W.nstates if W is not None else 0
    n = 4 + 1 + nw
    A = np.zeros((n, n))
    A[:4, :4] = A4
    A[4, :4] = Cs  # ξ̇ = e
    B = np.zeros((n, 4))  # columns: w∞, n_e, n_ω, u
    B[:4, 0], B[:4, 3] = Bd, Bu
    E, Ed, Xi, Wx = (np.zeros(n) for _ in range(4))
    E[:4], Ed[:4], Xi[4] = Cs, Cr, 1.0
    Dw = d["r_effort"]
    if W is not None:
        A[5:, 5:] = np.asarray(W.A)
        B[5:, 3] = np.asarray(W.B)[:, 0]
        Wx[5:] = np.asarray(W.C)[0]
        Dw = float(np.asarray(W.D)[0, 0])
    se, sw = math.radians(r["noise_deg"]), math.radians(r["gyro_noise_dps"])
    C = np.vstack([d["w_error"] * E, np.zeros(n), d["q_error"] * E, d["q_integral"] * Xi, Wx, E, Ed, Xi])
    D = np.zeros((8, 4))
    D[1, 3], D[4, 3], D[5, 1], D[6, 2] = d["w_effort"], Dw, se, sw
    return InnerPlant(control.ss(A, B, C, D), nmeas=3, ncon=1, z_inf=[0, 1], w_inf=[0], z_2=[2, 3, 4], w_2=[1, 2])


@dataclass
class InnerDesign:
    kind: str  # "hinf" or "mixed"
    design: Design
    K: control.StateSpace  # discrete, at the run rate (Tustin, as the rig's)
    gamma_opt: float


def design_inner(case: dict, kind: str, gamma_opt: float | None = None) -> InnerDesign:
    """Pure H∞ (γ minimized, then backed off) or mixed H2/H∞ (H2 minimized at γ = gamma_factor·γ_opt),
    with the same pole region, as `gspd design` makes the rig's."""
    d = case["design"]
    region = [Disk(2 * math.pi * d["pole_radius_hz"])]
    plain = inner_plant(case, rolloff=False)
    hinf_part = subplant(plain.P, plain.z_inf, plain.w_inf, plain.nmeas, plain.ncon)
    if kind == "hinf" or gamma_opt is None:
        h = hinf_lmi(hinf_part, plain.nmeas, plain.ncon, region=region, backoff=d["backoff"], design=True)
        gamma_opt = h.gamma_bound
    if kind == "hinf":
        des = h
    else:
        ip = inner_plant(case, rolloff=True)
        des = mixed_h2hinf(ip.P, ip.nmeas, ip.ncon, z_inf=ip.z_inf, w_inf=ip.w_inf, z_2=ip.z_2, w_2=ip.w_2,
                           gamma=d["gamma_factor"] * gamma_opt, region=region, backoff=d["backoff"])
    Kd = control.sample_system(des.K, 1.0 / case["run"]["rate_hz"], "tustin")
    return InnerDesign(kind, des, Kd, gamma_opt)
