"""The paper's five controllers on its gyro platform: NLPID, and MPC or ID-MPC over an H∞ or mixed
H2/H∞ inner loop (seed 003 Fig. 3, eq. 17: U = U0 − Uc).

The inner loop is gspd's own (gspd.control.inner.InnerLoop, the rig's code) running the LMI design
of gspd.paper.model; the NLPID is the rig's baseline (gspd.control.baselines.PID with the T_i
weights). The outer loop is a condensed MPC solved by OSQP at the outer rate, as the rig's is, on the
platform's own model: its prediction is the inner loop closed around the nominal platform, from a
steady-state Kalman estimate of the platform's state (the controller never sees the true state).
ID-MPC weighs [e, ė, ∫e] with the T_i weights of eqs. (26)–(28) at the present error; plain MPC
weighs e alone (the paper's distinction, eqs. 24–30).
"""

from __future__ import annotations

import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp

from ..config import config_from_dict, load_config
from ..control import shaping
from ..control.baselines import PID
from ..control.inner import InnerLoop
from ..design.artifact import Artifact
from ..model import GYRO_OUTPUTS
from .model import MNM, InnerDesign
from .sim import DiscretePlant

SHAPING = load_config()["shaping"]  # the T_i weights' constants: the config's defaults (docs/config.md)


def channel_of_output() -> list[int]:
    """The channel whose torque steers output i (s_i = q_a + f_b: channel b)."""
    return [b for _, b in GYRO_OUTPUTS]


class NLPID:
    """Seed 003's NLPID per output, on the channel that steers it (gspd.paper.model.pairing)."""

    def __init__(self, case: dict, gains: tuple[float, float, float], pairing: np.ndarray, nonlinear: bool = True):
        kp, ki, kd = gains
        cfg = config_from_dict({"loop": {"rate_hz": case["run"]["rate_hz"]},
                                "pid": {"kp": kp, "ki": ki, "kd": kd, "d_filter_hz": case["pid"]["d_filter_hz"]}})
        self.pid = PID(cfg, nonlinear=nonlinear)
        self.Pm = pairing * case["design"]["torque_scale_mNm"] * MNM

    def reset(self) -> None:
        self.pid.reset()

    def step(self, k: int, y: np.ndarray, r: np.ndarray, rdot: np.ndarray, sat: np.ndarray) -> np.ndarray:
        u = self.pid.step(y[:3] - r, y[3:] - rdot, np.sign(self.Pm.T @ sat))
        return self.Pm @ u


def assemble(inner: InnerDesign) -> Artifact:
    """The SISO design on each output, fed [e_i, ė_i, ξ_i], driving channel b(i): one 9 → 3 controller
    in the layout InnerLoop runs (y = [e(3), ė(3), ξ(3)])."""
    import control

    K = inner.K
    blk = control.append(K, K, K)
    perm = np.zeros((9, 9))
    for j in range(3):
        for m in range(3):
            perm[3 * j + m, 3 * m + j] = 1.0
    Q = np.zeros((3, 3))
    for i, b in enumerate(channel_of_output()):
        Q[b, i] = 1.0
    A, B, C, D = (np.asarray(M) for M in (blk.A, blk.B, blk.C, blk.D))
    return Artifact(A, B @ perm, Q @ C, Q @ D @ perm, float(K.dt), "paper", {"kind": inner.kind})


def closed_loop(plant: DiscretePlant, art: Artifact, us: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The inner loop closed around the platform at the tick: z⁺ = A z + B U0 + Br [r, ṙ], with
    z = [platform (12), ξ (3), K's state] and ξ advanced before K reads it (InnerLoop.step)."""
    dt = plant.dt
    Ap, Bu, C = plant.A, plant.Bu * us, plant.C
    Cs, Cr = C[:3], C[3:]
    nk = art.A.shape[0]
    nz = 15 + nk
    ip, ix, ik = slice(0, 12), slice(12, 15), slice(15, nz)
    Gy = np.zeros((9, nz))  # y = Gy z − Hy [r, ṙ]
    Gy[0:3, ip], Gy[3:6, ip], Gy[6:9, ip], Gy[6:9, ix] = Cs, Cr, dt * Cs, np.eye(3)
    Hy = np.zeros((9, 6))
    Hy[0:3, 0:3], Hy[3:6, 3:6], Hy[6:9, 0:3] = np.eye(3), np.eye(3), dt * np.eye(3)
    Ak, Bk, Ck, Dk = art.A, art.B, art.C, art.D
    Vz = np.hstack([np.zeros((3, 15)), Ck]) + Dk @ Gy  # v = Vz z + Vr [r, ṙ]
    Vr = -Dk @ Hy
    A = np.zeros((nz, nz))
    A[ip] = np.hstack([Ap, np.zeros((12, 3 + nk))]) + Bu @ Vz
    A[ix] = Gy[6:9]
    A[ik] = np.hstack([np.zeros((nk, 15)), Ak]) + Bk @ Gy
    B = np.zeros((nz, 3))
    B[ip] = Bu
    Br = np.zeros((nz, 6))
    Br[ip] = Bu @ Vr
    Br[ix] = -Hy[6:9]
    Br[ik] = -Bk @ Hy
    return A, B, Br


def spectral_radius(A: np.ndarray, p) -> float:
    """The closed loop's spectral radius without the platform's momentum modes (eigenvalue 1 for any
    controller: no precession torque changes h = ḟ + (H/J)·q, model.design_gyro)."""
    n = A.shape[0]
    T = np.eye(n)
    for c in range(3):  # (f, ḟ, q, q̇) → (f, h, q, q̇)
        T[4 * c + 1, 4 * c + 2] = p.H / p.J
    At = T @ A @ np.linalg.inv(T)
    keep = [i for i in range(n) if i not in (1, 5, 9)]
    return float(np.max(np.abs(np.linalg.eigvals(At[np.ix_(keep, keep)]))))


class OuterMPC:
    """U0 over the horizon, blocked to one move per outer period, against the inner loop's closed loop."""

    def __init__(self, case: dict, plant: DiscretePlant, art: Artifact, *, id_terms: bool):
        m, run = case["mpc"], case["run"]
        self.every = run["outer_every"]
        self.N = N = max(self.every, int(round(m["horizon_s"] / plant.dt)))
        self.nb = nb = -(-N // self.every)
        us = case["design"]["torque_scale_mNm"] * MNM
        self.A, self.B, self.Br = A, B, Br = closed_loop(plant, art, us)
        self.nz = nz = A.shape[0]
        ip, ix = slice(0, 12), slice(12, 15)
        Ap, C = plant.A, plant.C
        Cs, Cr = C[:3], C[3:]
        M = np.zeros((9, nz))  # the cost's outputs [e, ė, ξ] at a predicted state (ρ subtracted)
        M[0:3, ip], M[3:6, ip], M[6:9, ix] = Cs, Cr, np.eye(3)
        self.M = M
        # Γ: outputs over the horizon per blocked move
        G = np.zeros((9 * N, 3 * nb))
        Z = np.zeros((nz, 3 * nb))
        for j in range(N):
            Z = A @ Z
            Z[:, 3 * (j // self.every):3 * (j // self.every) + 3] += B
            G[9 * j:9 * j + 9] = M @ Z
        self.G = G
        r_u, r_d = m["r_effort"], m["r_rate"]
        Dm = np.eye(nb) - np.eye(nb, k=-1)
        self.R = np.kron(r_u * np.eye(nb) + r_d * Dm.T @ Dm, np.eye(3))
        self.r_d = r_d
        self.q = (m["q_error"], m["q_rate"] if id_terms else 0.0, m["q_integral"] if id_terms else 0.0)
        self.id_terms = id_terms
        self.umax = run["torque_limit_mNm"] * MNM / us
        self.weights = np.ones((3, 3))
        P = sp.triu(sp.csc_matrix(self._hessian()), format="csc")
        self.solver = osqp.OSQP()
        self.solver.setup(P, np.zeros(3 * nb), sp.identity(3 * nb, format="csc"), -self.umax * np.ones(3 * nb),
                          self.umax * np.ones(3 * nb), warm_starting=True, polishing=False, verbose=False,
                          adaptive_rho_interval=25, max_iter=200, eps_abs=1e-5, eps_rel=1e-5)
        self._P = P
        self.u0 = np.zeros(3)
        self.solves = self.fallbacks = 0
        # the platform's state: a steady-state Kalman filter on the nominal plant, the disturbance
        # torque as its process noise and the AHRS noise as the measurement's (a random-walk torque
        # state for an offset-free prediction was tried: no better on the nominal plant, unstable on the
        # Fig. 9 plant above ≈ 3 mN·m/s)
        sd = case["design"]["disturbance_scale_mNm"] * MNM
        Qw = sd ** 2 * plant.Bd @ plant.Bd.T + 1e-12 * np.eye(12)
        Rv = np.diag(np.repeat([np.radians(run["noise_deg"]), np.radians(run["gyro_noise_dps"])], 3) ** 2)
        Pk = scipy.linalg.solve_discrete_are(Ap.T, C.T, Qw, Rv)
        self.L = Pk @ C.T @ np.linalg.inv(C @ Pk @ C.T + Rv)
        self.Ap, self.Bu_si, self.C = Ap, plant.Bu, C
        self.xhat = np.zeros(12)

    def _wdiag(self) -> np.ndarray:
        qe, qr, qi = self.q
        t = self.weights
        w = np.concatenate([qe * t[:, 0] ** 2, qr * t[:, 1] ** 2, qi * t[:, 2] ** 2])
        return np.tile(w, self.N)

    def _hessian(self) -> np.ndarray:
        self._w = self._wdiag()
        return 2.0 * (self.G.T @ (self._w[:, None] * self.G) + self.R)

    def reset(self) -> None:
        self.xhat[:] = 0.0
        self.u0[:] = 0.0

    def observe(self, y: np.ndarray, U_prev: np.ndarray) -> None:
        x = self.Ap @ self.xhat + self.Bu_si @ U_prev
        self.xhat = x + self.L @ (y - self.C @ x)

    def plan(self, xi: np.ndarray, xk: np.ndarray, r: np.ndarray, rdot: np.ndarray) -> np.ndarray:
        """U0 (normalized torque) for the next outer period; r, ṙ: the reference from now over the
        horizon (N + 1, 3)."""
        if self.id_terms:
            e, ed = self.C[:3] @ self.xhat - r[0], self.C[3:] @ self.xhat - rdot[0]
            new = np.array([shaping.weights(e[a], ed[a], SHAPING) for a in range(3)])
            if np.any(np.abs(new - self.weights) > 0.05 * np.maximum(self.weights, 1e-3)):
                self.weights = new
                self._P.data[:] = sp.triu(sp.csc_matrix(self._hessian()), format="csc").data
                self.solver.update(Px=self._P.data)
        z = np.concatenate([self.xhat, xi, xk])
        free = np.empty(9 * self.N)
        for j in range(self.N):
            z = self.A @ z + self.Br @ np.concatenate([r[j], rdot[j]])
            o = free[9 * j:9 * j + 9]
            o[:] = self.M @ z
            o[0:3] -= r[j + 1]
            o[3:6] -= rdot[j + 1]
        q = 2.0 * (self.G.T @ (self._w * free))
        q[:3] -= 2.0 * self.r_d * self.u0
        self.solver.update(q=q)
        res = self.solver.solve(raise_error=False)
        self.solves += 1
        if res.info.status != "solved":
            self.fallbacks += 1
            return self.u0
        self.u0 = np.array(res.x[:3])
        return self.u0


class DoubleLoop:
    """(ID-)MPC over the inner loop: U = torque_scale·(U0 + v), v the inner loop's output."""

    def __init__(self, case: dict, plant: DiscretePlant, inner: InnerDesign, sig_r: np.ndarray, sig_rdot: np.ndarray,
                 *, id_terms: bool):
        self.art = assemble(inner)
        self.inner = InnerLoop(self.art, fade_s=0.0, antiwindup="conditional")  # the paper's reproduction: as measured
        self.mpc = OuterMPC(case, plant, self.art, id_terms=id_terms)
        self.us = case["design"]["torque_scale_mNm"] * MNM
        N = self.mpc.N
        self.r = np.vstack([sig_r, np.repeat(sig_r[-1:], N + 1, axis=0)])
        self.rdot = np.vstack([sig_rdot, np.zeros((N + 1, 3))])
        self.U = np.zeros(3)
        self.u0 = np.zeros(3)

    def reset(self) -> None:
        self.inner.reset()
        self.mpc.reset()
        self.U[:] = 0.0
        self.u0[:] = 0.0

    def step(self, k: int, y: np.ndarray, r: np.ndarray, rdot: np.ndarray, sat: np.ndarray) -> np.ndarray:
        self.mpc.observe(y, self.U)
        if k % self.mpc.every == 0:
            N = self.mpc.N
            self.u0 = self.mpc.plan(self.inner.xi.copy(), self.inner.x.copy(), self.r[k:k + N + 1], self.rdot[k:k + N + 1])
        v = self.inner.step(y[:3] - r, y[3:] - rdot, sat)
        self.U = self.us * (self.u0 + v)
        return self.U
