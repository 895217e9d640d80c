"""The outer loop: integral/derivative MPC (seed 003 eqs. 18–35) as one sparse QP solved by OSQP.

Per axis the prediction model is the servo (θ_s, ω_s) with ZOH at the outer period plus the error
integral ξ; the tracking error is e_k = θ_s,k + d_k − r_k with the base disturbance d extrapolated
from the estimator (d̂ + ḋ̂·t). The cost is Σ_k t1²q_e e_k² + t2²q_r ė_k² + t3²q_ξ ξ_k² + r_u u_k²
+ r_Δ (u_k − u_{k−1})², the T_i weights (ID-MPC; 1 for plain MPC) evaluated at the current error and
held over the horizon. Constraints: servo travel (the pulse limits), command change per step (the
servo slew), optional soft attitude limits with slacks; x(0) is an equality, never a bound.

OSQP practice (anchors §2): set up once; per solve only q, l, u change, and P (a refactorization)
only when a T_i weight moved by more than `weight_update_tol`; warm start; polishing off; a fixed
`adaptive_rho_interval` and a bounded `max_iter` for repeatable iteration counts. The status is
read every solve; when it is not `solved` the analytical law (35) — the unconstrained optimum of the
same cost — is projected onto the constraints instead, and counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp

from ..config import AXES, Config
from ..delays import loop_delay
from . import shaping

NX = 3  # θ_s, ω_s, ξ per axis


@dataclass
class MPCStats:
    solves: int = 0
    solved: int = 0
    fallbacks: int = 0  # status not solved: law (35) projected onto the constraints
    weight_updates: int = 0  # P refactorizations
    iterations_last: int = 0
    iterations_max: int = 0


def servo_discrete(natural_freq_hz: float, damping: float, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    wn = 2 * math.pi * natural_freq_hz
    A = np.array([[0.0, 1.0], [-wn * wn, -2 * damping * wn]])
    B = np.array([[0.0], [wn * wn]])
    M = scipy.linalg.expm(np.block([[A, B], [np.zeros((1, 3))]]) * Ts)
    return M[:2, :2], M[:2, 2:]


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
        # A command acts after the SSC-32 frame hold, the serial string and half a loop period: the
        # disturbance is predicted that far ahead of each step (the AHRS latency is the estimator's).
        d = loop_delay(cfg)
        self.lead = d.frame_hold + d.serial + d.sample
        Ts = self.Ts
        self.Ad, self.Bd = [], []
        for a in AXES:
            s = cfg["servos"][a]
            A2, B2 = servo_discrete(s["natural_freq_hz"], s["damping"], Ts)
            Ad = np.zeros((NX, NX))
            Ad[:2, :2] = A2
            Ad[2, 0], Ad[2, 2] = Ts, 1.0  # ξ_{k+1} = ξ_k + Ts·(θ_k + d_k − r_k)
            Bd = np.zeros((NX, 1))
            Bd[:2] = B2
            self.Ad.append(Ad)
            self.Bd.append(Bd)
        self.umin = [limits.angle_of(i, limits.lo[i]) if limits.scale[i] > 0 else limits.angle_of(i, limits.hi[i]) for i in range(3)]
        self.umax = [limits.angle_of(i, limits.hi[i]) if limits.scale[i] > 0 else limits.angle_of(i, limits.lo[i]) for i in range(3)]
        self.du = [limits.step[i] / abs(limits.scale[i]) * cfg["loop"]["outer_every"] for i in range(3)]
        self.ns = N if self.soft > 0 else 0  # slacks per axis
        self.nv = (N + 1) * NX + N + self.ns  # variables per axis
        self.weights = np.ones((3, 3))  # (axis, [t1, t2, t3]) in force in P
        self._build()
        self.u_plan = np.zeros((3, N))
        self.theta_plan = np.zeros((3, N + 1))  # predicted servo angles at the outer steps

    # ---- indices ------------------------------------------------------------------------------
    def _x(self, axis: int, k: int, j: int) -> int:
        return axis * self.nv + k * NX + j

    def _u(self, axis: int, k: int) -> int:
        return axis * self.nv + (self.N + 1) * NX + k

    def _s(self, axis: int, k: int) -> int:
        return axis * self.nv + (self.N + 1) * NX + self.N + k

    def _p_diag(self, axis: int) -> np.ndarray:
        t1, t2, t3 = self.weights[axis]
        qe, qr, qi = self.q
        N = self.N
        d = np.zeros(self.nv)
        d[NX:(N + 1) * NX] = np.tile([2 * qe * t1 * t1, 2 * qr * t2 * t2, 2 * qi * t3 * t3], N)
        base = (N + 1) * NX
        d[base:base + N] = 2 * self.r_u + 4 * self.r_d
        d[base + N - 1] = 2 * self.r_u + 2 * self.r_d
        d[base + N:] = 2e4
        return d

    def _build(self) -> None:
        N, nv = self.N, self.nv
        n = 3 * nv
        # P: diagonal weights, and −2 r_Δ between consecutive inputs (upper triangle for OSQP).
        rows, cols, vals = [], [], []
        self._pdiag_pos = []
        for a in range(3):
            d = self._p_diag(a)
            for i in range(nv):
                if d[i] != 0 or i < (N + 1) * NX:
                    rows.append(a * nv + i), cols.append(a * nv + i), vals.append(d[i])
            for k in range(N - 1):
                rows.append(self._u(a, k)), cols.append(self._u(a, k + 1)), vals.append(-2 * self.r_d)
        P = sp.csc_matrix((vals, (rows, cols)), shape=(n, n))
        P.sort_indices()
        self.P = P
        # Where each axis's state-weight entries sit in P.data (to update only those).
        lookup = {(r, c): i for i, (r, c) in enumerate(zip(*self._csc_rc(P)))}
        self._pmask = []  # which of an axis's variables have a diagonal entry in P
        self._pidx = []  # and where it sits in P.data
        for a in range(3):
            mask = np.array([(a * nv + i, a * nv + i) in lookup for i in range(nv)])
            self._pmask.append(mask)
            self._pidx.append(np.array([lookup[(a * nv + i, a * nv + i)] for i in range(nv) if mask[i]]))
        # A: x0 equality, dynamics, input bounds, input rate, (soft limits), slack bounds.
        A_rows, A_cols, A_vals = [], [], []
        l, u = [], []
        r = 0

        def add(row, col, val):
            A_rows.append(row), A_cols.append(col), A_vals.append(val)

        self._rows = {}
        for a in range(3):
            self._rows[("x0", a)] = r
            for j in range(NX):
                add(r, self._x(a, 0, j), 1.0)
                l.append(0.0), u.append(0.0)
                r += 1
            self._rows[("dyn", a)] = r
            Ad, Bd = self.Ad[a], self.Bd[a]
            for k in range(N):
                for j in range(NX):
                    add(r, self._x(a, k + 1, j), 1.0)
                    for jj in range(NX):
                        if Ad[j, jj] != 0:
                            add(r, self._x(a, k, jj), -Ad[j, jj])
                    if Bd[j, 0] != 0:
                        add(r, self._u(a, k), -Bd[j, 0])
                    l.append(0.0), u.append(0.0)
                    r += 1
            self._rows[("ubound", a)] = r
            for k in range(N):
                add(r, self._u(a, k), 1.0)
                l.append(self.umin[a]), u.append(self.umax[a])
                r += 1
            self._rows[("urate", a)] = r
            for k in range(N):
                add(r, self._u(a, k), 1.0)
                if k:
                    add(r, self._u(a, k - 1), -1.0)
                l.append(-self.du[a]), u.append(self.du[a])
                r += 1
            if self.ns:
                self._rows[("soft", a)] = r
                for k in range(N):
                    add(r, self._x(a, k + 1, 0), 1.0)
                    add(r, self._s(a, k), -1.0)
                    l.append(-np.inf), u.append(0.0)
                    add(r + 1, self._x(a, k + 1, 0), 1.0)
                    add(r + 1, self._s(a, k), 1.0)
                    l.append(0.0), u.append(np.inf)
                    r += 2
                for k in range(N):
                    add(r, self._s(a, k), 1.0)
                    l.append(0.0), u.append(np.inf)
                    r += 1
        A = sp.csc_matrix((A_vals, (A_rows, A_cols)), shape=(r, n))
        self._A = A
        self.l = np.array(l)
        self.u = np.array(u)
        self.qv = np.zeros(n)
        self.solver = osqp.OSQP()
        self.solver.setup(P, self.qv, A, self.l, self.u, warm_starting=True, polishing=False, verbose=False,
                          adaptive_rho_interval=25, max_iter=self.max_iter, eps_abs=1e-3, eps_rel=1e-3,
                          check_termination=5)
        self._offsets = np.zeros((3, N + 1, 2))  # (d_k − r_k, ḋ_k − ṙ_k)
        self._t_lead = np.arange(N + 1) * self.Ts + self.lead
        # Index arrays for the per-solve vector updates (no Python loop over the horizon).
        ks = np.arange(1, N + 1)
        self._iq_th = [a * nv + ks * NX for a in range(3)]
        self._iq_om = [a * nv + ks * NX + 1 for a in range(3)]
        self._ir_xi = [self._rows[("dyn", a)] + np.arange(N) * NX + 2 for a in range(3)]
        self._is = [np.array([self._s(a, k) for k in range(self.ns)], dtype=int) for a in range(3)]
        self._ir_soft = [self._rows[("soft", a)] + 2 * np.arange(N) if self.ns else None for a in range(3)]

    @staticmethod
    def _csc_rc(P: sp.csc_matrix):
        cols = np.repeat(np.arange(P.shape[1]), np.diff(P.indptr))
        return P.indices, cols

    # ---- per solve ----------------------------------------------------------------------------
    def solve(self, x0: np.ndarray, dist: np.ndarray, ref: np.ndarray, ref_rate: np.ndarray, u_prev) -> np.ndarray:
        """x0 (3, NX) current [θ_s, ω_s, ξ]; dist (3, 2) [d̂, ḋ̂]; ref/ref_rate (3, N+1) over the horizon;
        u_prev (3) the last commands. Returns the first command per axis (rad)."""
        N, Ts = self.N, self.Ts
        st = self.stats
        st.solves += 1
        t = self._t_lead
        offs = self._offsets
        np.subtract(dist[:, 0:1] + dist[:, 1:2] * t, ref, out=offs[:, :, 0])
        np.subtract(dist[:, 1:2], ref_rate, out=offs[:, :, 1])
        refresh = self.id_weights and st.solves % self.weight_every == 1 % self.weight_every
        if refresh:
            new_w = np.array([shaping.weights(x0[a, 0] + offs[a, 0, 0], x0[a, 1] + offs[a, 0, 1], self.shaping) for a in range(3)])
        if refresh and np.any(np.abs(new_w - self.weights) > self.tol * np.maximum(np.abs(self.weights), 1e-3)):
            self.weights = new_w
            data = self.P.data
            for a in range(3):
                data[self._pidx[a]] = self._p_diag(a)[self._pmask[a]]
            self.solver.update(Px=data)
            st.weight_updates += 1
        q, l, u = self.qv, self.l, self.u
        qe, qr, _ = self.q
        for a in range(3):
            t1, t2, _ = self.weights[a]
            off = self._offsets[a]
            q[self._iq_th[a]] = 2 * qe * t1 * t1 * off[1:, 0]
            q[self._iq_om[a]] = 2 * qr * t2 * t2 * off[1:, 1]
            q[self._u(a, 0)] = -2 * self.r_d * u_prev[a]
            if self.ns:
                q[self._is[a]] = 1e3
                rs = self._ir_soft[a]
                u[rs] = self.soft - off[1:, 0]
                l[rs + 1] = -self.soft - off[1:, 0]
            r0 = self._rows[("x0", a)]
            l[r0:r0 + NX] = x0[a]
            u[r0:r0 + NX] = x0[a]
            c = Ts * off[:N, 0]  # ξ rows: + Ts (d_k − r_k)
            l[self._ir_xi[a]] = c
            u[self._ir_xi[a]] = c
            ru = self._rows[("urate", a)]
            l[ru] = u_prev[a] - self.du[a]
            u[ru] = u_prev[a] + self.du[a]
        self.solver.update(q=q, l=l, u=u)
        res = self.solver.solve(raise_error=False)
        it = int(res.info.iter)
        st.iterations_last = it
        st.iterations_max = max(st.iterations_max, it)
        if res.info.status == "solved":
            st.solved += 1
            z = res.x
            for a in range(3):
                base = a * self.nv
                self.u_plan[a] = z[base + (N + 1) * NX: base + (N + 1) * NX + N]
                self.theta_plan[a] = z[base: base + (N + 1) * NX: NX]
        else:
            st.fallbacks += 1
            self._fallback(x0, u_prev)
        return self.u_plan[:, 0]

    def _fallback(self, x0: np.ndarray, u_prev) -> None:
        """Law (35): the unconstrained optimum of the same cost, projected onto travel and slew."""
        for a in range(3):
            U = self.analytic(a, x0[a], u_prev[a])
            prev = u_prev[a]
            for k in range(self.N):
                U[k] = min(max(U[k], prev - self.du[a], self.umin[a]), prev + self.du[a], self.umax[a])
                prev = U[k]
            self.u_plan[a] = U
            self.theta_plan[a] = self.predict(a, x0[a], U)[:, 0]

    def predict(self, a: int, x0: np.ndarray, U: np.ndarray, offsets: bool = True) -> np.ndarray:
        """States over the horizon from x(0) and the inputs U (with the disturbance/reference offsets)."""
        X = np.zeros((self.N + 1, NX))
        X[0] = x0
        off = self._offsets[a]
        for k in range(self.N):
            X[k + 1] = self.Ad[a] @ X[k] + self.Bd[a][:, 0] * U[k]
            if offsets:
                X[k + 1, 2] += self.Ts * off[k, 0]
        return X

    def analytic(self, a: int, x0: np.ndarray, u_prev: float) -> np.ndarray:
        """ũ = (HᵀQH + R)⁻¹ [HᵀQ(Ŷ_r − S x(0)) + R ũ_r] (eq. 35) for axis `a`: the condensed form of
        the same cost, with the offsets in Ŷ_r and the r_Δ term on u_{−1} in R ũ_r."""
        N = self.N
        free = self.predict(a, x0, np.zeros(N)).ravel()  # S x(0) and the offsets' response
        Hm = np.column_stack([self.predict(a, np.zeros(NX), np.eye(N)[j], offsets=False).ravel() for j in range(N)])
        t1, t2, t3 = self.weights[a]
        qe, qr, qi = self.q
        w = np.tile([qe * t1 * t1, qr * t2 * t2, qi * t3 * t3], N + 1)
        w[:NX] = 0.0  # x(0) is given
        target = np.zeros((N + 1, NX))
        target[:, 0] = -self._offsets[a][:, 0]  # e_k = θ_k + (d_k − r_k) = 0
        target[:, 1] = -self._offsets[a][:, 1]
        D = np.eye(N) - np.eye(N, k=-1)
        R = self.r_u * np.eye(N) + self.r_d * D.T @ D
        rhs = Hm.T @ (w * (target.ravel() - free))
        rhs[0] += self.r_d * u_prev
        return np.linalg.solve(Hm.T @ (w[:, None] * Hm) + R, rhs)
