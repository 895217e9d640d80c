"""Output-feedback synthesis by LMIs: H∞, H2 and mixed H2/H∞ with pole regions, continuous or discrete.

Scherer, Gahinet & Chilali (1997), "Multiobjective output-feedback control via LMI optimization",
IEEE TAC 42(7): the linearizing change of variables (X, Y, K̂, L̂, M̂, N̂) with one Lyapunov matrix
common to every objective (which makes the reported numbers upper bounds), solved with cvxpy and
Clarabel. Discrete time uses the discrete bounded real lemma and the discrete H2 conditions under the
same change of variables. Conventions follow `control.hinfsyn`: P's last `nmeas` outputs are y, its
last `ncon` inputs are u, and u = K y closes the loop through `P.lft(K, nmeas, ncon)`.

Every controller is rebuilt from the LMI solution by SVD and verified a posteriori (see `verify`).
A solver status other than optimal, or a failed verification, raises `SynthesisError`.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Sequence

import control
import cvxpy as cp
import numpy as np
import scipy.linalg

from .errors import SynthesisError  # noqa: F401  (re-exported: the design's one error type)
from .verify import Verification, verify_closed_loop


@dataclass(frozen=True)
class Plant:
    """A generalized plant split into its blocks."""

    A: np.ndarray
    B1: np.ndarray
    B2: np.ndarray
    C1: np.ndarray
    C2: np.ndarray
    D11: np.ndarray
    D12: np.ndarray
    D21: np.ndarray
    D22: np.ndarray
    dt: float  # 0 continuous, > 0 discrete (python-control's `dt`; True is not accepted)

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def discrete(self) -> bool:
        return self.dt != 0


def split(P: control.StateSpace, nmeas: int, ncon: int) -> Plant:
    A, B, C, D = (np.asarray(M, dtype=float) for M in (P.A, P.B, P.C, P.D))
    nw, nz = B.shape[1] - ncon, C.shape[0] - nmeas
    if nw < 1 or nz < 1 or ncon < 1 or nmeas < 1:
        raise SynthesisError(f"partition: P has {B.shape[1]} inputs and {C.shape[0]} outputs; ncon={ncon}, nmeas={nmeas} leave no w or z")
    dt = P.dt
    if dt is True:
        raise SynthesisError("P.dt is True (discrete, unspecified period): give the sample time in seconds")
    dt = 0.0 if dt in (None, 0) else float(dt)
    part = Plant(A, B[:, :nw], B[:, nw:], C[:nz], C[nz:], D[:nz, :nw], D[:nz, nw:], D[nz:, :nw], D[nz:, nw:], dt)
    if np.any(part.D22 != 0):
        raise SynthesisError("D22 (y from u) must be zero: loop-shift the plant first")
    return part


def _unstable(eig: np.ndarray, discrete: bool, tol: float = 1e-9) -> np.ndarray:
    return eig[np.abs(eig) >= 1 - tol] if discrete else eig[eig.real >= -tol]


def check_stabilizable_detectable(p: Plant) -> None:
    """PBH test on every mode that is not strictly stable; names the offending mode."""
    eig = np.linalg.eigvals(p.A)
    n = p.n
    for lam in _unstable(eig, p.discrete):
        M = p.A - lam * np.eye(n)
        if np.linalg.matrix_rank(np.hstack([M, p.B2]), tol=1e-8 * max(1.0, np.abs(M).max())) < n:
            raise SynthesisError(f"(A, B2) is not stabilizable: mode λ={lam:.4g} cannot be moved by u")
        if np.linalg.matrix_rank(np.vstack([M, p.C2]), tol=1e-8 * max(1.0, np.abs(M).max())) < n:
            raise SynthesisError(f"(A, C2) is not detectable: mode λ={lam:.4g} is not seen in y")


# -------------------------------------------------------------------------------------------
# Pole regions (Chilali & Gahinet 1996 LMI regions), on the transformed closed loop.
# -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Disk:
    """Poles inside |s − center| < radius (continuous: rad/s; discrete: inside the unit circle)."""

    radius: float
    center: float = 0.0


@dataclass(frozen=True)
class HalfPlane:
    """Continuous time: Re(s) < −alpha (a decay rate of at least alpha, 1/s)."""

    alpha: float


@dataclass(frozen=True)
class Sector:
    """Continuous time: poles in the cone of half-angle `angle` (rad) about the negative real axis."""

    angle: float


Region = Disk | HalfPlane | Sector


def in_region(poles: np.ndarray, region: Sequence[Region], tol: float = 1e-6) -> list[str]:
    """Which region constraints the poles violate (empty: all respected)."""
    bad = []
    for r in region:
        if isinstance(r, Disk):
            worst = np.max(np.abs(poles - r.center))
            if worst > r.radius * (1 + tol):
                bad.append(f"disk |p - {r.center}| < {r.radius}: worst {worst:.4g}")
        elif isinstance(r, HalfPlane):
            worst = np.max(poles.real)
            if worst > -r.alpha + tol * max(1.0, r.alpha):
                bad.append(f"half-plane Re(p) < -{r.alpha}: worst {worst:.4g}")
        elif isinstance(r, Sector):
            ang = np.abs(np.angle(-poles))
            if np.max(ang) > r.angle + 1e-4:
                bad.append(f"sector half-angle {r.angle:.4g} rad: worst {np.max(ang):.4g}")
    return bad


# -------------------------------------------------------------------------------------------
# The LMI problem.
# -------------------------------------------------------------------------------------------


@dataclass
class _Vars:
    X: cp.Variable
    Y: cp.Variable
    K: cp.Variable
    L: cp.Variable
    M: cp.Variable
    N: cp.Variable
    AA: cp.Expression
    XX: cp.Expression


def _sym(M: cp.Expression) -> cp.Expression:
    return 0.5 * (M + M.T)


class _Builder:
    def __init__(self, p: Plant, eps: float):
        self.p = p
        self.eps = eps
        n, nu, ny = p.n, p.B2.shape[1], p.C2.shape[0]
        X = cp.Variable((n, n), symmetric=True, name="X")
        Y = cp.Variable((n, n), symmetric=True, name="Y")
        K = cp.Variable((n, n), name="Khat")
        L = cp.Variable((n, ny), name="Lhat")
        M = cp.Variable((nu, n), name="Mhat")
        N = cp.Variable((nu, ny), name="Nhat")
        I = np.eye(n)
        AA = cp.bmat([[p.A @ Y + p.B2 @ M, p.A + p.B2 @ N @ p.C2], [K, X @ p.A + L @ p.C2]])
        XX = cp.bmat([[Y, I], [I, X]])
        self.v = _Vars(X, Y, K, L, M, N, AA, XX)
        self.constraints: list = [_sym(XX) >> eps * np.eye(2 * n)]

    def channel(self, zi: Sequence[int], wi: Sequence[int]):
        p, v = self.p, self.v
        zi, wi = list(zi), list(wi)
        B1, C1 = p.B1[:, wi], p.C1[zi, :]
        D11, D12, D21 = p.D11[np.ix_(zi, wi)], p.D12[zi, :], p.D21[:, wi]
        BB = cp.vstack([B1 + p.B2 @ v.N @ D21, v.X @ B1 + v.L @ D21])
        CC = cp.hstack([C1 @ v.Y + D12 @ v.M, C1 + D12 @ v.N @ p.C2])
        DD = D11 + D12 @ v.N @ D21
        return BB, CC, DD, len(zi), len(wi)

    def hinf(self, zi, wi, gamma) -> None:
        """Bounded real lemma, ‖T_zw‖∞ < γ (γ a number or a cvxpy variable)."""
        BB, CC, DD, nz, nw = self.channel(zi, wi)
        AA, XX, n2, eps = self.v.AA, self.v.XX, 2 * self.p.n, self.eps
        if self.p.discrete:
            Z = np.zeros
            M = cp.bmat([
                [XX, AA, BB, Z((n2, nz))],
                [AA.T, XX, Z((n2, nw)), CC.T],
                [BB.T, Z((nw, n2)), gamma * np.eye(nw), DD.T],
                [Z((nz, n2)), CC, DD, gamma * np.eye(nz)],
            ])
            self.constraints.append(_sym(M) >> eps * np.eye(2 * n2 + nw + nz))
        else:
            M = cp.bmat([
                [AA + AA.T, BB, CC.T],
                [BB.T, -gamma * np.eye(nw), DD.T],
                [CC, DD, -gamma * np.eye(nz)],
            ])
            self.constraints.append(_sym(M) << -eps * np.eye(n2 + nw + nz))

    def h2(self, zi, wi) -> cp.Expression:
        """H2 conditions; returns trace(Q), an upper bound on ‖T_zw‖₂²."""
        BB, CC, DD, nz, nw = self.channel(zi, wi)
        AA, XX, n2, eps = self.v.AA, self.v.XX, 2 * self.p.n, self.eps
        Q = cp.Variable((nz, nz), symmetric=True, name="Q")
        if self.p.discrete:
            M1 = cp.bmat([[XX, AA, BB], [AA.T, XX, np.zeros((n2, nw))], [BB.T, np.zeros((nw, n2)), np.eye(nw)]])
            M2 = cp.bmat([[Q, CC, DD], [CC.T, XX, np.zeros((n2, nw))], [DD.T, np.zeros((nw, n2)), np.eye(nw)]])
            self.constraints += [_sym(M1) >> eps * np.eye(2 * n2 + nw), _sym(M2) >> eps * np.eye(nz + n2 + nw)]
        else:
            self.constraints.append(DD == 0)  # a finite continuous H2 norm needs no feedthrough
            M1 = cp.bmat([[AA + AA.T, BB], [BB.T, -np.eye(nw)]])
            M2 = cp.bmat([[Q, CC], [CC.T, XX]])
            self.constraints += [_sym(M1) << -eps * np.eye(n2 + nw), _sym(M2) >> eps * np.eye(nz + n2)]
        return cp.trace(Q)

    def region(self, region: Sequence[Region]) -> None:
        AA, XX, n2, eps = self.v.AA, self.v.XX, 2 * self.p.n, self.eps
        for r in region:
            if isinstance(r, Disk):
                M = cp.bmat([[-r.radius * XX, AA - r.center * XX], [AA.T - r.center * XX, -r.radius * XX]])
                self.constraints.append(_sym(M) << -eps * np.eye(2 * n2))
            elif self.p.discrete:
                raise SynthesisError(f"{type(r).__name__} regions are continuous-time; use a Disk in discrete time")
            elif isinstance(r, HalfPlane):
                self.constraints.append(_sym(AA + AA.T + 2 * r.alpha * XX) << -eps * np.eye(n2))
            elif isinstance(r, Sector):
                s, c = np.sin(r.angle), np.cos(r.angle)
                M = cp.bmat([[s * (AA + AA.T), c * (AA - AA.T)], [c * (AA.T - AA), s * (AA + AA.T)]])
                self.constraints.append(_sym(M) << -eps * np.eye(2 * n2))


@dataclass
class SolveInfo:
    status: str
    solve_time_s: float
    stages: list[str] = field(default_factory=list)


def _solve(objective, constraints, stage: str, info: SolveInfo, solver_opts: dict, *, guess: bool = False) -> float:
    """Solve one stage with Clarabel; anything but status optimal raises.

    `guess`: an optimization whose value only seeds the certified stage after it. There an
    inaccurate or failed Clarabel run is retried with SCS, and an inaccurate value is accepted as an
    estimate; every bound reported rests on a later Clarabel solve with status optimal.
    """
    prob = cp.Problem(objective, constraints)
    attempts = [("CLARABEL", solver_opts)]
    if solver_opts.get("chordal_decomposition_enable", True):
        # Clarabel splits the LMIs' blocks along their zeros (chordal decomposition); Clarabel 0.11
        # then failed the discrete mixed H2/H∞ design at every stage (solver_error,
        # tests/test_design.py) that it solves on the blocks whole. Each attempt is in info.stages.
        attempts.append(("CLARABEL", {**solver_opts, "chordal_decomposition_enable": False}))
    attempts += [("SCS", {"eps": 1e-7, "max_iters": 20000})] if guess else []
    for name, opts in attempts:
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="Solution may be inaccurate")  # the status says so
                prob.solve(solver=name, **opts)
            status = prob.status
        except cp.SolverError:
            status = "solver_error"
        info.solve_time_s += time.perf_counter() - t0
        whole = " whole" if name == "CLARABEL" and opts.get("chordal_decomposition_enable") is False else ""
        info.stages.append(f"{stage} [{name.lower()}{whole}]: {status}")
        info.status = status
        if status == cp.OPTIMAL:
            return float(prob.value)
        if "infeasible" in status:
            break
        if guess and status == cp.OPTIMAL_INACCURATE and prob.value is not None and np.isfinite(prob.value):
            return float(prob.value)
    kind = "infeasible" if "infeasible" in info.status else "not solved"
    raise SynthesisError(f"{stage}: LMIs {kind} (solver status {info.status})")


DEFAULT_SOLVER_OPTS = {"max_iter": 500}  # Clarabel's own tolerances (1e-8) sit well below eps·scale


def _exact_feedthrough(p: Plant, N: np.ndarray, zi: Sequence[int], wi: Sequence[int]) -> np.ndarray:
    """N (the controller's D) moved by the least-squares correction that makes the continuous H2
    channel's feedthrough D11 + D12·N·D21 exactly 0: the solver meets the equality only to its
    tolerance, and a D of 2.5e-12 was read as an infinite H2 norm (verify.h2_norm). A residual beyond
    solver precision is left for the verification to refuse."""
    D11, D12, D21 = p.D11[np.ix_(list(zi), list(wi))], p.D12[list(zi), :], p.D21[:, list(wi)]
    op = np.kron(D21.T, D12)  # vec(D12·N·D21) = (D21ᵀ ⊗ D12)·vec(N), column-major vec
    r = op @ N.ravel(order="F") + D11.ravel(order="F")
    if not np.any(r) or np.abs(r).max() > 1e-6:
        return N
    return N - np.linalg.lstsq(op, r, rcond=None)[0].reshape(N.shape, order="F")


def _reconstruct(p: Plant, v: _Vars, h2_channel: tuple | None = None) -> tuple[control.StateSpace, float]:
    """K from the LMI variables: U Vᵀ = I − XY by SVD, then invert the change of variables (`h2_channel`:
    a continuous H2 channel's (z, w), whose feedthrough is made exactly 0)."""
    X, Y, Kh, Lh, Mh, Nh = (np.asarray(x.value) for x in (v.X, v.Y, v.K, v.L, v.M, v.N))
    n = p.n
    S = np.eye(n) - X @ Y
    Us, s, Vt = np.linalg.svd(S)
    if s.min() <= 0:
        raise SynthesisError("reconstruction: I − XY is singular")
    U = Us * np.sqrt(s)
    V = Vt.T * np.sqrt(s)
    A, B2, C2 = p.A, p.B2, p.C2
    Dk = Nh if h2_channel is None else _exact_feedthrough(p, Nh, *h2_channel)
    Ck = np.linalg.solve(V, (Mh - Dk @ C2 @ Y).T).T
    Bk = np.linalg.solve(U, Lh - X @ B2 @ Dk)
    rest = Kh - X @ A @ Y - U @ Bk @ C2 @ Y - X @ B2 @ Ck @ V.T - X @ B2 @ Dk @ C2 @ Y
    Ak = np.linalg.solve(U, np.linalg.solve(V, rest.T).T)
    K = control.ss(Ak, Bk, Ck, Dk, p.dt)
    return K, float(s.max() / s.min())


@dataclass
class Design:
    """A verified controller with its bounds and actuals."""

    K: control.StateSpace
    gamma_bound: float | None
    h2_bound: float | None
    verification: Verification
    cond_I_minus_XY: float
    region: tuple[Region, ...]
    channels: dict
    info: SolveInfo

    @property
    def gamma(self) -> float | None:
        return self.verification.hinf

    @property
    def h2(self) -> float | None:
        return self.verification.h2

    def summary(self) -> dict:
        v = self.verification
        return {
            "gamma_bound": self.gamma_bound, "gamma_actual": v.hinf,
            "h2_bound": self.h2_bound, "h2_actual": v.h2,
            "max_pole_abs": float(np.max(np.abs(v.poles))), "spectral_abscissa": v.abscissa,
            "cond_I_minus_XY": self.cond_I_minus_XY, "controller_order": int(self.K.nstates),
            "solve_time_s": self.info.solve_time_s, "stages": list(self.info.stages),
        }


def _tustin_plant(p: Plant) -> Plant:
    """The continuous plant whose H∞ problem is the discrete one's (bilinear map; D22 dropped, which
    changes the controllers by a loop shift but not the achievable γ)."""
    n = p.n
    alpha = 2.0 / p.dt
    M = np.linalg.inv(np.eye(n) + p.A)
    r = np.sqrt(2 * alpha)
    B, C = np.hstack([p.B1, p.B2]), np.vstack([p.C1, p.C2])
    D = np.block([[p.D11, p.D12], [p.D21, p.D22]])
    Ac, Bc, Cc, Dc = alpha * M @ (p.A - np.eye(n)), r * M @ B, r * C @ M, D - C @ M @ B
    nw, nz = p.B1.shape[1], p.C1.shape[0]
    return Plant(Ac, Bc[:, :nw], Bc[:, nw:], Cc[:nz], Cc[nz:], Dc[:nz, :nw], Dc[:nz, nw:], Dc[nz:, :nw],
                 np.zeros_like(p.D22), 0.0)


def _tustin_region(region: Sequence[Region], dt: float) -> list[Region]:
    """A z-plane disk maps to an s-plane disk under s = (2/T)(z − 1)/(z + 1) (Möbius: circles to circles)."""
    out = []
    for r in region:
        lo, hi = r.center - r.radius, r.center + r.radius
        if lo <= -1 or hi >= 1:
            raise SynthesisError(f"discrete disk center {r.center} radius {r.radius} must lie inside the unit circle")
        s1, s2 = (2 / dt) * (lo - 1) / (lo + 1), (2 / dt) * (hi - 1) / (hi + 1)
        out.append(Disk(radius=abs(s2 - s1) / 2, center=(s1 + s2) / 2))
    return out


def _certify(build, p: Plant, region, gamma_bound, h2_cap, info: SolveInfo, opts: dict, eps: float):
    """The certified stage: the LMIs at the backed-off bounds, solved to status optimal.

    First as a margin maximization (MATLAB's feasp form: every strict LMI ⪰ t·I, max t ≤ 1), which
    lands near the analytic centre, well away from the singular I − XY of the optimum; if the solver
    cannot finish that one, as a plain feasibility problem with the fixed strictness `eps`.
    Returns the builder holding the solution (its `trace`: the H2 certificate trace(Q), or None),
    or None when neither form is certified.
    """
    t = cp.Variable(name="margin")
    b, tr, _ = build(p, region, gamma_bound, h2_cap, margin=t)
    try:
        _solve(cp.Maximize(t), b.constraints + [t <= 1.0], "max-margin at backed-off bounds", info, opts)
        if t.value is not None and t.value > 0:
            b.trace = tr
            return b
        info.stages[-1] += f" (margin {float(t.value):.3g} <= 0: infeasible)"
        return None
    except SynthesisError:
        pass
    b, tr, _ = build(p, region, gamma_bound, h2_cap)
    try:
        _solve(cp.Minimize(0), b.constraints, f"feasibility (eps={eps:g}) at backed-off bounds", info, opts)
        b.trace = tr
        return b
    except SynthesisError:
        return None


def _bisect_gamma(build, p: Plant, region, info: SolveInfo, opts: dict, eps: float, backoff: float) -> float:
    """Smallest γ (to within `backoff`) at which the H∞ and H2 LMIs share a Lyapunov matrix.

    Direct minimization of γ with the H2 LMIs present is numerically fragile (Clarabel fails near the
    optimum on Scherer Ex. 7), so bisect on certified feasibility problems, starting from the pure
    H∞ optimum (a lower bound: the common Lyapunov matrix can only raise γ). Continuous time only.
    """
    lo_b, _, gv = build(p, region, with_h2=False)  # the pure H∞ problem: the same channel, no H2 LMIs
    lo = _solve(cp.Minimize(gv), lo_b.constraints, "minimize pure H-inf gamma (lower bound)", info, opts, guess=True)
    hi = lo * (1 + backoff)
    while _certify(build, p, region, hi, None, info, opts, eps) is None:
        lo, hi = hi, hi * 2.0
        if hi > lo * 1e6 or len(info.stages) > 200:
            raise SynthesisError("no gamma makes the H-inf and H2 LMIs jointly feasible: " + info.stages[-1])
    while hi / lo > 1 + backoff:
        mid = np.sqrt(lo * hi)
        if _certify(build, p, region, mid, None, info, opts, eps) is None:
            lo = mid
        else:
            hi = mid
    return hi


def _balance(p: Plant) -> Plant:
    """Diagonal state scaling (scipy's matrix balancing): K only sees y and u, so it is unchanged."""
    _, T = scipy.linalg.matrix_balance(p.A, permute=False, separate=True)
    d = T[0] if isinstance(T, tuple) else np.diag(T)
    Ti = 1.0 / d
    return Plant((p.A * d) * Ti[:, None], p.B1 * Ti[:, None], p.B2 * Ti[:, None], p.C1 * d, p.C2 * d,
                 p.D11, p.D12, p.D21, p.D22, p.dt)


def _run(
    P: control.StateSpace, nmeas: int, ncon: int, *, z_inf, w_inf, z_2, w_2, gamma, region, backoff, eps, solver_opts,
    bound: float = 1e4,
) -> Design:
    p0 = split(P, nmeas, ncon)
    check_stabilizable_detectable(p0)
    p = _balance(p0)
    region = tuple(region or ())
    opts = {**DEFAULT_SOLVER_OPTS, **(solver_opts or {})}
    info = SolveInfo(status="", solve_time_s=0.0)
    want_inf, want_2 = z_inf is not None, z_2 is not None

    def build(plant: Plant, regions, gamma_value=None, h2_cap=None, margin=None, with_h2=True):
        b = _Builder(plant, eps if margin is None else margin)
        n = plant.n
        b.constraints += [b.v.X << bound * np.eye(n), b.v.Y << bound * np.eye(n)]  # a compact feasible set
        g = None
        if want_inf:
            g = cp.Variable(name="gamma") if gamma_value is None else gamma_value
            b.hinf(z_inf, w_inf, g)
        tr = b.h2(z_2, w_2) if want_2 and with_h2 else None
        if h2_cap is not None:
            b.constraints.append(tr <= h2_cap)
        b.region(regions)
        return b, tr, g

    gamma_bound = h2_bound = h2_cap = None
    # Stage 1: the optimum of the primary objective. A discrete H∞ optimum is computed on the Tustin
    # plant: the same γ, and a continuous problem is far better conditioned at fast sampling.
    if want_inf and gamma is None and want_2 and p.discrete:
        raise SynthesisError(
            "discrete mixed H2/H-inf with gamma minimized is not supported: the bisection's certified "
            "feasibility problems are too ill-conditioned at fast sampling; give gamma (a Pareto sweep "
            "over gamma shows the trade-off)")
    if want_inf and gamma is None and want_2:
        gamma_bound = _bisect_gamma(build, p, region, info, opts, eps, backoff)
    elif want_inf and gamma is None:
        if p.discrete:
            b, _, g = build(_balance(_tustin_plant(p0)), _tustin_region(region, p.dt))
            stage = "minimize gamma (Tustin plant: the same γ, better conditioned at fast sampling)"
        else:
            b, _, g = build(p, region)
            stage = "minimize gamma"
        g_opt = _solve(cp.Minimize(g), b.constraints, stage, info, opts, guess=True)
        gamma_bound = g_opt * (1 + backoff)
    elif want_inf:
        gamma_bound = float(gamma)
    if want_2:
        b, tr, _ = build(p, region, gamma_bound)
        label = "minimize H2" + (f" at gamma={gamma_bound:.6g}" if want_inf else "")
        h2_cap = _solve(cp.Minimize(tr), b.constraints, label, info, opts, guess=True) * (1 + backoff) ** 2
    # Final stage: certified LMIs at the backed-off bounds (see _certify). An interior point near the
    # analytic centre keeps I − XY far from singular (measured on Scherer Ex. 7: cond ~1e3–1e5 at a
    # 0.2–1 % back-off against 4e8 when maximizing a conditioning margin on X, Y instead).
    b = _certify(build, p, region, gamma_bound, h2_cap, info, opts, eps)
    widen = 0
    while b is None:
        # The optimum was a solver's estimate and proved too tight: widen the back-off (logged in
        # info.stages), never past a given γ.
        widen += 1
        if widen > 8 or (gamma is not None and not want_2):
            raise SynthesisError("no certified solution at the backed-off bounds: " + "; ".join(info.stages))
        if want_inf and gamma is None:
            gamma_bound *= 1 + 2 * backoff
        if want_2:
            h2_cap *= 1.5  # an SCS estimate can be well below the certified optimum
        b = _certify(build, p, region, gamma_bound, h2_cap, info, opts, eps)
    if want_2:
        # trace(Q) at the certified point bounds ‖T‖₂² and is often far below the cap it had to meet.
        h2_bound = float(np.sqrt(max(min(h2_cap, float(b.trace.value)), 0.0)))
    K, cond = _reconstruct(p, b.v, (z_2, w_2) if want_2 and not p.discrete else None)
    channels = {"z_inf": list(z_inf) if want_inf else None, "w_inf": list(w_inf) if want_inf else None,
                "z_2": list(z_2) if want_2 else None, "w_2": list(w_2) if want_2 else None}
    ver = verify_closed_loop(P, K, nmeas, ncon, z_inf=z_inf, w_inf=w_inf, z_2=z_2, w_2=w_2)
    problems = ver.problems(gamma_bound=gamma_bound, h2_bound=h2_bound)
    problems += in_region(ver.poles, region)
    if problems:
        raise SynthesisError("verification failed: " + "; ".join(problems))
    return Design(K, gamma_bound, h2_bound, ver, cond, region, channels, info)


def _all(n: int) -> list[int]:
    return list(range(n))


def hinf_lmi(P: control.StateSpace, nmeas: int, ncon: int, *, region=None, backoff: float = 0.002, eps: float = 1e-6,
             solver_opts: dict | None = None, design: bool = False):
    """H∞ output feedback over all of P's w → z: returns (K, γ actual), or the Design with design=True."""
    nw, nz = P.ninputs - ncon, P.noutputs - nmeas
    d = _run(P, nmeas, ncon, z_inf=_all(nz), w_inf=_all(nw), z_2=None, w_2=None, gamma=None, region=region,
             backoff=backoff, eps=eps, solver_opts=solver_opts)
    return d if design else (d.K, d.gamma)


def h2_lmi(P: control.StateSpace, nmeas: int, ncon: int, *, region=None, backoff: float = 0.002, eps: float = 1e-6,
           solver_opts: dict | None = None, design: bool = False):
    """H2 output feedback over all of P's w → z: returns (K, ‖T‖₂ actual), or the Design with design=True."""
    nw, nz = P.ninputs - ncon, P.noutputs - nmeas
    d = _run(P, nmeas, ncon, z_inf=None, w_inf=None, z_2=_all(nz), w_2=_all(nw), gamma=None, region=region,
             backoff=backoff, eps=eps, solver_opts=solver_opts)
    return d if design else (d.K, d.h2)


def mixed_h2hinf(P: control.StateSpace, nmeas: int, ncon: int, *, z_inf: Sequence[int], w_inf: Sequence[int],
                 z_2: Sequence[int], w_2: Sequence[int], gamma: float | None = None, region=None, backoff: float = 0.02,
                 eps: float = 1e-6, solver_opts: dict | None = None) -> Design:
    """Minimize the H2 bound of z_2←w_2 subject to ‖z_inf←w_inf‖∞ < γ and the pole region (hinfmix).

    γ given: a hard bound. γ None: first minimized, then backed off by `backoff` (1–5 % costs nothing
    in γ and keeps the controller's poles realizable, anchors §3.4).
    """
    return _run(P, nmeas, ncon, z_inf=z_inf, w_inf=w_inf, z_2=z_2, w_2=w_2, gamma=gamma, region=region,
                backoff=backoff, eps=eps, solver_opts=solver_opts)
