"""Design models as python-control StateSpace objects: the lab rig's servo gimbal and the paper's gyro GSP.

Radians and seconds throughout. Axis order is (pitch, yaw, roll), the AHRS's Euler order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np
import scipy.signal
from scipy.spatial.transform import Rotation

from .config import AXES, Config, design_value
from .delays import LoopDelay, loop_delay  # noqa: F401  (re-exported for the design model)



def coupling(pitch0: float) -> np.ndarray:
    """∂(platform Euler pitch, yaw, roll)/∂(gimbal pitch, yaw, roll) at gimbal pitch `pitch0`.

    The gimbal stacks yaw → roll → pitch (R = Ry(ψ)·Rz(φ)·Rx(θ)); the AHRS decomposes YXZ. At zero
    pitch the matrix is the identity; at large pitch yaw and roll mix (central differences).
    """
    def euler(j: np.ndarray) -> np.ndarray:
        yaw, pitch, roll = Rotation.from_euler("YZX", [j[1], j[2], j[0]]).as_euler("YXZ")
        return np.array([pitch, yaw, roll])

    h = 1e-6
    j0 = np.array([pitch0, 0.0, 0.0])
    return np.column_stack([(euler(j0 + h * e) - euler(j0 - h * e)) / (2 * h) for e in np.eye(3)])


def design_coupling(cfg) -> np.ndarray:
    """The coupling the inner-loop design sees: the identity when the daemon decouples at run time
    (`controller.decouple`, at the pitch servo's angle each tick), else `coupling` at
    `model.operating_pitch_deg`."""
    if cfg["controller"]["decouple"]:
        return np.eye(3)
    return coupling(math.radians(cfg["model"]["operating_pitch_deg"]))


def servo_axis(natural_freq_hz: float, damping: float) -> control.StateSpace:
    """θ̈ = ωn²(u − θ) − 2ζωn θ̇; states (θ, θ̇), input u (commanded angle), outputs (θ, θ̇)."""
    wn = 2 * math.pi * natural_freq_hz
    A = np.array([[0.0, 1.0], [-wn * wn, -2 * damping * wn]])
    return control.ss(A, [[0.0], [wn * wn]], np.eye(2), np.zeros((2, 1)))


def delay(tau: float, order: int) -> control.StateSpace:
    """Padé approximant of e^{−sτ} (unit gain, order `order`), in a well-scaled realization.

    The unit-delay approximant (coefficients of order 1) is realized by scipy and time-scaled,
    A = A₁/τ, B = B₁/√τ, C = C₁/√τ: entries of order 1/τ. Not python-control's tf → ss, which
    balances only when slycot is installed; without it the companion form (entries ~1/τ²) made the
    design's stabilizability test fail on a plain `pip install`."""
    if tau <= 0:
        return control.ss([], [], [], [[1.0]])
    num, den = control.pade(1.0, order)
    A, B, C, D = scipy.signal.tf2ss(num, den)
    r = math.sqrt(tau)
    return control.ss(A / tau, B / r, C / r, D)


def rig_servos(cfg: Config, axes=AXES, *, bandwidth_scale: float = 1.0, delay_scale: float = 1.0) -> control.StateSpace:
    """The delayed servos of `axes`: input u (commands, rad), outputs (θ…, θ̇…) in `axes` order."""
    tau = loop_delay(cfg).total * delay_scale
    blocks = []
    for axis in axes:
        s = cfg["servos"][axis]
        blocks.append(servo_axis(s["natural_freq_hz"] * bandwidth_scale, s["damping"]) * delay(tau, cfg["model"]["pade_order"]))
    sys = control.append(*blocks)  # outputs interleaved (θ_a, θ̇_a, θ_b, θ̇_b, …)
    k = len(axes)
    order = [2 * i for i in range(k)] + [2 * i + 1 for i in range(k)]
    return control.ss(sys.A, sys.B, np.asarray(sys.C)[order], np.asarray(sys.D)[order])


@dataclass(frozen=True)
class InnerPlant:
    """The generalized plant of the inner loop and the index lists of its channels."""

    P: control.StateSpace
    nmeas: int
    ncon: int
    z_inf: list[int]
    w_inf: list[int]
    z_2: list[int]
    w_2: list[int]


def inner_plant(cfg: Config, axes=AXES, *, bandwidth_scale: float = 1.0, delay_scale: float = 1.0,
                rolloff: bool = True, jacobian: np.ndarray | None = None) -> InnerPlant:
    """Generalized plant of the inner-loop design (docs/design.md) for the rig (continuous time).

    States: delayed servos, base disturbance d (first-order filtered w∞), error integral ξ.
    e = J·θ + d (attitude error against the outer loop's trajectory; J the axis coupling),
    ė = J·θ̇ + ḋ, ξ̇ = e.
    Inputs: w∞ = base disturbance drive (k), w2 = AHRS angle and gyro noise (2k), u = servo commands (k).
    Outputs: z∞ = [w_e·e, w_u·u], z2 = [q_e·e, q_ξ·ξ, W(s)·u], y = [e + n_e, ė + n_ω, ξ] (3k);
    W(s) = r_u flat, or with `rolloff` and design.rolloff_gain > 1 rising that many times above
    design.rolloff_hz (effort_rolloff: the H2 part pays for the command's noise and vibration; its
    states come last, and the pure H∞ problem, which does not see them, is built without).
    One axis (k = 1) or all three (k = 3, coupled through J: the design's, `design_coupling`, or
    the given `jacobian`, the plant's own at some pitch, to verify a controller there).
    """
    d = cfg["design"]
    k = len(axes)
    servos = rig_servos(cfg, axes, bandwidth_scale=bandwidth_scale, delay_scale=delay_scale)
    idx = [AXES.index(a) for a in axes]
    J = (design_coupling(cfg) if jacobian is None else jacobian)[np.ix_(idx, idx)] if k == 3 else np.eye(k)
    wd = 2 * math.pi * cfg["model"]["disturbance_hz"]
    ns = servos.nstates
    As, Bs, Cs = (np.asarray(M) for M in (servos.A, servos.B, servos.C))
    Cth, Cdth = Cs[:k], Cs[k:]
    n = ns + 2 * k  # servos, disturbance, integral
    i_d, i_xi = slice(ns, ns + k), slice(ns + k, ns + 2 * k)
    dist = math.radians(d["disturbance_deg"])
    Ik, zk = np.eye(k), np.zeros((k, k))
    A = np.zeros((n, n))
    A[:ns, :ns] = As
    A[i_d, i_d] = -wd * Ik
    E_x = np.zeros((k, n))  # e = E_x x
    E_x[:, :ns] = J @ Cth
    E_x[:, i_d] = Ik
    A[i_xi, :] = E_x
    Edot_x = np.zeros((k, n))  # ė = Edot_x x + Edot_w w∞
    Edot_x[:, :ns] = J @ Cdth
    Edot_x[:, i_d] = -wd * Ik
    Bw_inf = np.zeros((n, k))
    Bw_inf[i_d, :] = wd * dist * Ik
    Edot_w = wd * dist * Ik
    Bu = np.zeros((n, k))
    Bu[:ns, :] = Bs
    Xi = np.zeros((k, n))
    Xi[:, i_xi] = Ik
    ne, nw = math.radians(d["noise_deg"]), math.radians(d["gyro_noise_dps"])
    # Rows: z∞ (2k), z2 (3k), y (3k). Columns: w∞ (k), w2 (2k), u (k).
    C = np.vstack([d["w_error"] * E_x, np.zeros((k, n)), d["q_error"] * E_x, d["q_integral"] * Xi, np.zeros((k, n)),
                   E_x, Edot_x, Xi])
    D = np.block([
        [zk, zk, zk, zk],
        [zk, zk, zk, design_value(cfg, "w_effort") * Ik],
        [zk, zk, zk, zk],
        [zk, zk, zk, zk],
        [zk, zk, zk, d["r_effort"] * Ik],
        [zk, ne * Ik, zk, zk],
        [Edot_w, zk, nw * Ik, zk],
        [zk, zk, zk, zk],
    ])
    B = np.hstack([Bw_inf, np.zeros((n, 2 * k)), Bu])
    if rolloff and d["rolloff_gain"] > 1:  # z2's effort rows through W(s): W's states appended
        W = effort_rolloff(k, d["r_effort"], d["rolloff_hz"], d["rolloff_gain"])
        nw = W.nstates
        A = np.block([[A, np.zeros((n, nw))], [np.zeros((nw, n)), np.asarray(W.A)]])
        B = np.vstack([B, np.hstack([np.zeros((nw, 3 * k)), np.asarray(W.B)])])
        C = np.hstack([C, np.zeros((8 * k, nw))])
        C[4 * k:5 * k, n:] = np.asarray(W.C)
        D[4 * k:5 * k, 3 * k:] = np.asarray(W.D)
    P = control.ss(A, B, C, D)
    r = lambda a, b: list(range(a, b))  # noqa: E731
    return InnerPlant(P, nmeas=3 * k, ncon=k, z_inf=r(0, 2 * k), w_inf=r(0, k), z_2=r(2 * k, 5 * k), w_2=r(k, 3 * k))


# ---------------------------------------------------------------------------------------------
# The paper's gyro-stabilized platform, eqs. (2)–(16) (seed 003), per channel and cross-coupled.
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GyroParams:
    """J, I, D, K, H of eqs. (2)–(7); SI units. The defaults are gspd.paper.params's (the paper gives
    no numbers: a 250 g platform with a small control-moment gyro per axis)."""

    J: float = 2.0e-3  # platform inertia about each axis, kg·m²
    I: float = 1.0e-4  # gimbal (precession) inertia, kg·m²
    D: float = 5.0e-3  # precession damping, N·m·s/rad
    K: float = 2.0e-2  # precession stiffness, N·m/rad
    H: float = 2.0e-2  # rotor angular momentum, N·m·s


# Channel c of eqs. (2)–(7) holds the platform angle f_c and the precession angle of the gyro whose
# input axis is c: X → q_z, Y → q_x, Z → q_y. The outputs (8)–(10) mix two channels each:
# s_x = q_z + f_z, s_y = q_x + f_x, s_z = q_y + f_y, i.e. s_x = q(X) + f(Z), s_y = q(Y) + f(X),
# s_z = q(Z) + f(Y) — the input/output axis coupling the paper names as the 3-axis GSP's main problem.
GYRO_OUTPUTS = ((0, 2), (1, 0), (2, 1))  # output i = q of channel a + f of channel b


def gyro_gsp(p: GyroParams = GyroParams()) -> control.StateSpace:
    """Three channels of (2)–(10): J f̈ = T_d − H q̇ (T_n = T_d − T_s, T_s = H q̇, eq. 11),
    (I s² + D s + K) q = H s f + U_p, coupled through the outputs (8)–(10) (GYRO_OUTPUTS).

    States per channel (f, ḟ, q, q̇), channels X, Y, Z. Inputs [U_p (X, Y, Z), T_d (x, y, z)], N·m;
    outputs [s_x, s_y, s_z, ṡ_x, ṡ_y, ṡ_z], rad and rad/s (the AHRS's angles and gyro rates).
    """
    A1 = np.array([
        [0, 1, 0, 0],
        [0, 0, 0, -p.H / p.J],
        [0, 0, 0, 1],
        [0, p.H / p.I, -p.K / p.I, -p.D / p.I],
    ])
    Bu1 = np.array([[0], [0], [0], [1 / p.I]])
    Bd1 = np.array([[0], [1 / p.J], [0], [0]])
    A = np.kron(np.eye(3), A1)
    B = np.hstack([np.kron(np.eye(3), Bu1), np.kron(np.eye(3), Bd1)])
    E = np.eye(12)
    C = np.vstack([E[4 * a + 2] + E[4 * b] for a, b in GYRO_OUTPUTS]
                  + [E[4 * a + 3] + E[4 * b + 1] for a, b in GYRO_OUTPUTS])
    return control.ss(A, B, C, np.zeros((6, 6)))


def effort_rolloff(k: int, weight: float, corner_hz: float, gain: float) -> control.StateSpace:
    """W(s) = weight·(1 + s/ω₁)/(1 + s/ω₂) on k channels, ω₂ = gain·ω₁: the effort weight is `weight`
    below the corner and `gain` times that far above it, so an H2 design pays for the command's
    high-frequency content (sensor noise, vibration) and leaves it out (seed 003's claim for its H2
    part)."""
    w2 = 2 * math.pi * corner_hz * gain
    I = np.eye(k)
    return control.ss(-w2 * I, w2 * I, weight * (1 - gain) * I, weight * gain * I)
