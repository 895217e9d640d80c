"""The outer loop: integral/derivative MPC (seed 003 eqs. 18–35) as one condensed QP solved by OSQP.

Per axis the prediction model is the servo (θ_s, ω_s) with ZOH at the outer period plus the error
integral ξ; the tracking error is e_k = θ_s,k + d_k − r_k with the base disturbance d extrapolated
from the estimator (d̂ + ḋ̂·t, and a modelled sway [h, ḣ] as the oscillation it is:
`disturbance_rows`). The cost is Σ_k t1²q_e e_k² + t2²q_r ė_k² + t3²q_ξ ξ_k² + r_u u_k²
+ r_Δ (u_k − u_{k−1})², the T_i weights (ID-MPC; 1 for plain MPC) evaluated at the current error and
held over the horizon. Constraints: servo travel (the pulse limits), command change per step (the
servo slew), optional soft attitude limits with slacks; x(0) is an equality, never a bound.

The QP is the paper's condensed form (33)–(35): the states are eliminated through the prediction
X = S_ζ x(0) + (offset response) + H U, H the Toeplitz of Markov parameters, and the inputs are
optionally move-blocked (`mpc.free_moves`; off by default: on the compare scenario blocking after
3–10 free moves cost 10–25 % in tracking for 15–45 % less solve time). OSQP practice (anchors §2): set up once; per solve only q, l, u change, and P (a
refactorization) only when a T_i weight moved by more than `weight_update_tol`; warm start;
polishing off; a fixed `adaptive_rho_interval` and a bounded `max_iter` for repeatable iteration
counts. The status is read every solve; when it is not `solved` the analytical law (35) — the
unconstrained optimum of the same cost — is projected onto the constraints instead, and counted.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp

from ..config import AXES, Config
from ..delays import loop_delay
from . import shaping
from .estimator import sway_hz

EPS = 1e-3  # OSQP's absolute and relative tolerance: a first move within ~EPS of a bound sits on it

NX = 3  # θ_s, ω_s, ξ per axis


@dataclass
class MPCStats:
    solves: int = 0
    solved: int = 0
    fallbacks: int = 0  # status not solved: law (35) projected onto the constraints
    fail_streak: int = 0  # consecutive fallbacks (the daemon's solver fault)
    weight_updates: int = 0  # P refactorizations
    iterations_last: int = 0
    iterations_max: int = 0
    solve_ns_last: int = 0  # OSQP update(q, l, u) + solve of the last call


def servo_discrete(natural_freq_hz: float, damping: float, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    wn = 2 * math.pi * natural_freq_hz
    A = np.array([[0.0, 1.0], [-wn * wn, -2 * damping * wn]])
    B = np.array([[0.0], [wn * wn]])
    M = scipy.linalg.expm(np.block([[A, B], [np.zeros((1, 3))]]) * Ts)
    return M[:2, :2], M[:2, 2:]


ND = 4  # the disturbance per axis as the MPC takes it: [d, ḋ, h, ḣ] (d, ḋ without the sway h, ḣ)


def disturbance_rows(t: np.ndarray, sway_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(len(t), ND) each: the base angle and its rate at times `t` from [d, ḋ, h, ḣ] now — d a ramp,
    h an oscillation at `sway_hz` (for 0 there is no h: its columns are the ramp's, on zeros)."""
    P, Q = np.zeros((len(t), ND)), np.zeros((len(t), ND))
    P[:, 0], P[:, 1], Q[:, 1] = 1.0, t, 1.0
    if sway_hz > 0:
        w = 2 * math.pi * sway_hz
        P[:, 2], P[:, 3] = np.cos(w * t), np.sin(w * t) / w
        Q[:, 2], Q[:, 3] = -w * np.sin(w * t), np.cos(w * t)
    else:
        P[:, 2], P[:, 3], Q[:, 3] = 1.0, t, 1.0
    return P, Q


def blocking(N: int, free_moves: int) -> list[int]:
    """Move-blocking lengths summing to N: `free_moves` single steps, then doubling blocks
    (0: every move free, no blocking)."""
    if free_moves <= 0 or free_moves >= N:
        return [1] * N
    lengths, cur = [1] * free_moves, 2
    while sum(lengths) < N:
        lengths.append(min(cur, N - sum(lengths)))
        cur *= 2
    return lengths


class IDMPC:
    def __init__(self, cfg: Config, limits, id_weights: bool | None = None):
        m = cfg["mpc"]
        self.Ts = cfg["loop"]["outer_every"] / cfg["loop"]["rate_hz"]
        self.N = N = max(2, int(round(m["horizon_s"] / self.Ts)))
        self.id_weights = m["id_weights"] if id_weights is None else id_weights
        self.shaping = cfg["shaping"]
        self.q = (m["q_error"], m["q_rate"], m["q_integral"])
        self.r_u, self.r_d = m["r_effort"], m["r_rate"]
        self.tol = m["weight_update_tol"]
        self.weight_every = m["weight_every"]
        self.soft = math.radians(m["attitude_limit_deg"])
        self.max_iter = m["max_iter"]
        self.stats = MPCStats()
        # One delay model (`gspd.delays`): the estimator takes the whole transport delay (frame hold,
        # serial string, AHRS latency), so its state is for the moment the command now sent reaches
        # the servo; what is left is the loop's own hold, half a period, by which the disturbance is
        # predicted ahead of each step.
        self.lead = loop_delay(cfg).sample
        Ts = self.Ts
        self.Ad, self.Bd = [], []
        for a in AXES:
            s = cfg["servos"][a]
            A2, B2 = servo_discrete(s["natural_freq_hz"], s["damping"], Ts)
            Ad = np.zeros((NX, NX))
            Ad[:2, :2] = A2
            Ad[2, 0], Ad[2, 2] = Ts, 1.0  # ξ_{k+1} = ξ_k + Ts·(θ_k + d_k − r_k)
            Bd = np.zeros(NX)
            Bd[:2] = B2[:, 0]
            self.Ad.append(Ad)
            self.Bd.append(Bd)
        self.umin = [limits.angle_of(i, limits.lo[i]) if limits.scale[i] > 0 else limits.angle_of(i, limits.hi[i]) for i in range(3)]
        self.umax = [limits.angle_of(i, limits.hi[i]) if limits.scale[i] > 0 else limits.angle_of(i, limits.lo[i]) for i in range(3)]
        self.du = [limits.step[i] / abs(limits.scale[i]) * cfg["loop"]["outer_every"] for i in range(3)]
        self.blocks = blocking(N, m["free_moves"])
        nb = self.nb = len(self.blocks)
        E = np.zeros((N, nb))
        k = 0
        for j, L in enumerate(self.blocks):
            E[k:k + L, j] = 1.0
            k += L
        self.E = E
        D = np.eye(N) - np.eye(N, k=-1)
        self.R_E = E.T @ (self.r_u * np.eye(N) + self.r_d * D.T @ D) @ E
        self.e1 = E.T @ D.T[:, 0]  # the u_{-1} term of the rate cost
        # Prediction matrices per axis: X = Sx x0 + Sc c + Hm U (rows: k = 0..N, NX states each).
        self.Sx, self.Sc, self.HE, self.Hm = [], [], [], []
        for a in range(3):
            Sx = np.zeros(((N + 1) * NX, NX))
            Sc = np.zeros(((N + 1) * NX, N))
            Hm = np.zeros(((N + 1) * NX, N))
            Ak = np.eye(NX)
            for kk in range(N + 1):
                Sx[kk * NX:(kk + 1) * NX] = Ak
                Ak = self.Ad[a] @ Ak
            for j in range(N):  # input j (or ξ offset j) enters at step j + 1
                v_u = self.Bd[a].copy()
                v_c = np.array([0.0, 0.0, 1.0])
                for kk in range(j + 1, N + 1):
                    Hm[kk * NX:(kk + 1) * NX, j] = v_u
                    Sc[kk * NX:(kk + 1) * NX, j] = v_c
                    v_u, v_c = self.Ad[a] @ v_u, self.Ad[a] @ v_c
            self.Sx.append(Sx)
            self.Sc.append(Sc)
            self.Hm.append(Hm)
            self.HE.append(Hm @ E)
        self.weights = np.ones((3, 3))  # (axis, [t1, t2, t3]) in force in P
        self.ns = 1 if self.soft > 0 else 0  # one slack per axis: the worst violation over the horizon
        self.nz = nb + self.ns
        self._offsets = np.zeros((3, N + 1, 2))  # (d_k − r_k, ḋ_k − ṙ_k)
        self._t_lead = np.arange(N + 1) * Ts + self.lead
        rows = [disturbance_rows(self._t_lead, f) for f in sway_hz(cfg)]
        self._dP = np.stack([r[0] for r in rows])  # (3, N+1, ND): d_k from [d, ḋ, h, ḣ]
        self._dQ = np.stack([r[1] for r in rows])  # ḋ_k
        self._wv = [None, None, None]
        self._T = np.zeros((N + 1, NX))
        self._build()
        self.u_plan = np.zeros((3, N))
        self.theta_plan = np.zeros((3, N + 1))  # predicted servo angles at the outer steps

    # ---- the QP -------------------------------------------------------------------------------
    def _w(self, a: int) -> np.ndarray:
        return self._wv[a]

    def _weights_vector(self, a: int) -> np.ndarray:
        t1, t2, t3 = self.weights[a]
        qe, qr, qi = self.q
        w = np.tile([qe * t1 * t1, qr * t2 * t2, qi * t3 * t3], self.N + 1)
        w[:NX] = 0.0  # x(0) is given
        return w

    def _hessian(self, a: int) -> np.ndarray:
        self._wv[a] = self._weights_vector(a)
        HE = self.HE[a]
        Hb = 2.0 * (HE.T @ (self._w(a)[:, None] * HE) + self.R_E)
        if self.ns:
            Hb = np.block([[Hb, np.zeros((self.nb, 1))], [np.zeros((1, self.nb)), np.array([[2e4]])]])
        return Hb

    def _p_data(self) -> np.ndarray:
        return sp.triu(sp.block_diag([self._hessian(a) for a in range(3)]), format="csc").data

    def _build(self) -> None:
        nb, nz, N = self.nb, self.nz, self.N
        P = sp.triu(sp.block_diag([self._hessian(a) for a in range(3)]), format="csc")
        self.P = P
        rows, cols, vals, l, u = [], [], [], [], []
        r = 0
        self._rows = {}
        for a in range(3):
            o = a * nz
            self._rows[("bound", a)] = r
            for j in range(nb):
                rows.append(r), cols.append(o + j), vals.append(1.0)
                l.append(self.umin[a]), u.append(self.umax[a])
                r += 1
            self._rows[("rate", a)] = r
            for j in range(nb):  # V_0 − u_{−1}, then V_j − V_{j−1}: one step of slew at each block edge
                rows.append(r), cols.append(o + j), vals.append(1.0)
                if j:
                    rows.append(r), cols.append(o + j - 1), vals.append(-1.0)
                l.append(-self.du[a]), u.append(self.du[a])
                r += 1
            if self.ns:
                self._rows[("soft", a)] = r
                th = self.HE[a][NX::NX]  # θ rows, k = 1..N
                for k in range(N):
                    for sign in (1.0, -1.0):  # ±θ_k − s ≤ lim ∓ (free_k + off_k)
                        for j in range(nb):
                            if th[k, j] != 0:
                                rows.append(r), cols.append(o + j), vals.append(sign * th[k, j])
                        rows.append(r), cols.append(o + nb), vals.append(-1.0)
                        l.append(-np.inf), u.append(0.0)
                        r += 1
                rows.append(r), cols.append(o + nb), vals.append(1.0)
                l.append(0.0), u.append(np.inf)
                r += 1
        A = sp.csc_matrix((vals, (rows, cols)), shape=(r, 3 * nz))
        self._A = A
        self.l, self.u = np.array(l), np.array(u)
        self.qv = np.zeros(3 * nz)
        self.solver = osqp.OSQP()
        self.solver.setup(P, self.qv, A, self.l, self.u, warm_starting=True, polishing=False, verbose=False,
                          adaptive_rho_interval=25, max_iter=self.max_iter, eps_abs=EPS, eps_rel=EPS,
                          check_termination=5)

    def _free(self, a: int, x0: np.ndarray) -> np.ndarray:
        """S_ζ x(0) plus the response to the ξ offsets: the prediction with U = 0."""
        return self.Sx[a] @ x0 + self.Sc[a] @ (self.Ts * self._offsets[a][:self.N, 0])

    def _target(self, a: int) -> np.ndarray:
        T = self._T
        np.negative(self._offsets[a], out=T[:, :2])  # e_k = θ_k + (d_k − r_k) = 0, likewise its rate
        return T.ravel()

    def _gradient(self, a: int, free: np.ndarray, u_prev: float) -> np.ndarray:
        return 2.0 * (self.HE[a].T @ (self._w(a) * (free - self._target(a))) - self.r_d * u_prev * self.e1)

    # ---- per solve ----------------------------------------------------------------------------
    def weights_due(self) -> bool:
        """Whether the next solve is one that re-evaluates the T_i weights (every `weight_every`-th)."""
        return self.id_weights and (self.stats.solves + 1) % self.weight_every == 1 % self.weight_every

    def refresh_weights(self, e, edot) -> bool:
        """The T_i weights at errors `e`, `edot` (3 each, rad, rad/s); P is refactored (≈ 0.1–0.5 ms)
        only when one moved by more than `weight_update_tol`. True when P changed."""
        new_w = np.array([shaping.weights(e[a], edot[a], self.shaping) for a in range(3)])
        if not np.any(np.abs(new_w - self.weights) > self.tol * np.maximum(np.abs(self.weights), 1e-3)):
            return False
        self.weights = new_w
        self.P.data[:] = self._p_data()
        self.solver.update(Px=self.P.data)
        self.stats.weight_updates += 1
        return True

    def solve(self, x0: np.ndarray, dist: np.ndarray, ref: np.ndarray, ref_rate: np.ndarray, u_prev,
              weights: bool = True) -> np.ndarray:
        """x0 (3, NX) current [θ_s, ω_s, ξ]; dist (3, ND) [d̂, ḋ̂, ĥ, ḣ̂] (d without the sway h; `ND`); ref/ref_rate (3, N+1) over the horizon;
        u_prev (3) the last commands. Returns the first command per axis (rad). `weights=False`: the
        caller refreshed the T_i weights itself (in an earlier tick, to spread the work)."""
        st = self.stats
        offs = self._offsets
        np.einsum("akj,aj->ak", self._dP, dist, out=offs[:, :, 0])  # the base over the horizon, in place
        offs[:, :, 0] -= ref
        np.einsum("akj,aj->ak", self._dQ, dist, out=offs[:, :, 1])
        offs[:, :, 1] -= ref_rate
        if weights and self.weights_due():
            self.refresh_weights(x0[:, 0] + offs[:, 0, 0], x0[:, 1] + offs[:, 0, 1])
        st.solves += 1
        q, l, u = self.qv, self.l, self.u
        frees = []
        for a in range(3):
            o = a * self.nz
            free = self._free(a, x0[a])
            frees.append(free)
            q[o:o + self.nb] = self._gradient(a, free, u_prev[a])
            rr = self._rows[("rate", a)]
            l[rr], u[rr] = u_prev[a] - self.du[a], u_prev[a] + self.du[a]
            if self.ns:
                q[o + self.nb] = 1e3
                rs = self._rows[("soft", a)]
                off = free[NX::NX] + offs[a, 1:, 0]  # e_k with U = 0
                u[rs:rs + 2 * self.N:2] = self.soft - off
                u[rs + 1:rs + 2 * self.N:2] = self.soft + off
        t0 = time.perf_counter_ns()
        self.solver.update(q=q, l=l, u=u)
        res = self.solver.solve(raise_error=False)
        st.solve_ns_last = time.perf_counter_ns() - t0
        it = int(res.info.iter)
        st.iterations_last = it
        st.iterations_max = max(st.iterations_max, it)
        if res.info.status == "solved":
            st.solved += 1
            st.fail_streak = 0
            for a in range(3):
                V = res.x[a * self.nz:a * self.nz + self.nb]
                self.u_plan[a] = self.E @ V
                self.theta_plan[a] = (frees[a] + self.HE[a] @ V)[0::NX]
                # the first move onto its bounds exactly: OSQP meets them to ε (1e-3, relative too)
                self.u_plan[a, 0] = min(max(self.u_plan[a, 0], u_prev[a] - self.du[a], self.umin[a]), u_prev[a] + self.du[a], self.umax[a])
        else:
            st.fallbacks += 1
            st.fail_streak += 1
            for a in range(3):
                U = self.E @ self._unconstrained(a, frees[a], u_prev[a])
                prev = u_prev[a]
                for k in range(self.N):
                    U[k] = min(max(U[k], prev - self.du[a], self.umin[a]), prev + self.du[a], self.umax[a])
                    prev = U[k]
                self.u_plan[a] = U
                self.theta_plan[a] = (frees[a] + self.Hm[a] @ U)[0::NX]
        return self.u_plan[:, 0]

    def sensitivity(self) -> np.ndarray:
        """(3, 2, 7): ∂[u_0, θ_1]/∂[θ_s, ω_s, ξ, d, ḋ, h, ḣ] of the unconstrained optimum at the T_i weights
        in force. The feedback phase of a solve made ahead (Diehl's real-time iteration: prepare
        before the measurement, correct linearly after it) moves the plan by this times the
        innovation of the newest frame; exact while no constraint is active, the limits clip it."""
        return self.law()[:, :, :NX + ND]

    def law(self) -> np.ndarray:
        """(3, 2, 8): ∂[u_0, θ_1]/∂[θ_s, ω_s, ξ, d, ḋ, h, ḣ, u_{−1}], the unconstrained optimum (the
        linear law (35)) at the T_i weights in force and zero reference: what the whole-loop analysis
        (`gspd.design.wholeloop`) closes the loop with."""
        N, Ts, nz = self.N, self.Ts, NX + ND
        out = np.zeros((3, 2, nz + 1))
        for a in range(3):
            dtarget = np.zeros(((N + 1) * NX, nz))  # −∂target/∂z: target θ_k = −(d_k − r_k), ω_k = −(ḋ_k − ṙ_k)
            dtarget[0::NX, NX:] = self._dP[a]
            dtarget[1::NX, NX:] = self._dQ[a]
            dfree = np.zeros(((N + 1) * NX, nz))  # ∂(prediction with U = 0)/∂z
            dfree[:, :NX] = self.Sx[a]
            dfree[:, NX:] = self.Sc[a] @ (Ts * self._dP[a][:N])  # the ξ offsets Ts·(d_k − r_k)
            Hb = self._hessian(a)[: self.nb, : self.nb]  # also sets the weights vector in force
            dgrad = np.hstack([2.0 * self.HE[a].T @ (self._w(a)[:, None] * (dfree + dtarget)), -2.0 * self.r_d * self.e1[:, None]])
            dV = -np.linalg.solve(Hb, dgrad)  # the gradient's ∂/∂z and ∂/∂u_{−1}
            out[a, 0] = self.E[0] @ dV
            out[a, 1, :nz] = (dfree + self.HE[a] @ dV[:, :nz])[NX]  # θ at step 1
            out[a, 1, nz] = (self.HE[a] @ dV[:, nz])[NX]
        return out

    def starve(self, on: bool) -> None:
        """Fault injection: one OSQP iteration from a cold start per solve (every solve then fails
        into the fallback, as a solver that cannot converge in its budget does)."""
        self.solver.update_settings(max_iter=1 if on else self.max_iter, warm_starting=not on)

    def _unconstrained(self, a: int, free: np.ndarray, u_prev: float) -> np.ndarray:
        H = self._hessian(a)[: self.nb, : self.nb]
        return np.linalg.solve(H, -self._gradient(a, free, u_prev))

    def analytic(self, a: int, x0: np.ndarray, u_prev: float) -> np.ndarray:
        """ũ = (HᵀQH + R)⁻¹ [HᵀQ(Ŷ_r − S x(0)) + R ũ_r] (eq. 35) for axis `a`, on the blocked inputs,
        at the offsets of the last solve: the unconstrained optimum of the QP's cost."""
        return self.E @ self._unconstrained(a, self._free(a, np.asarray(x0, dtype=float)), u_prev)
